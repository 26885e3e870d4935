"""Property: no sequence of commands opens both valves of a channel, even for one write."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from tailctl.config import Config, LimitsConfig
from tailctl.hal.mock import MockI2CBus, MockPCF8575
from tailctl.hal.pcf8575 import PCF8575
from tailctl.hal.valves import ValveBank, ValveState, guard_states, valve_openings

STATES = st.sampled_from(list(ValveState))
COMMAND = st.one_of(
    st.tuples(st.just("write"), st.lists(STATES, min_size=10, max_size=10)),
    st.tuples(st.just("channel"), st.integers(0, 9), STATES),
    st.tuples(
        st.just("guarded"),
        st.lists(STATES, min_size=10, max_size=10),
        st.lists(st.floats(0.0, 300.0), min_size=10, max_size=10),
    ),
    st.tuples(st.just("off")),
    st.tuples(st.just("nack"), st.integers(1, 3)),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(COMMAND, max_size=40))
def test_interlock_and_pressure_guard(commands: list[tuple]) -> None:
    valves = Config().valves
    limits = LimitsConfig()
    bus = MockI2CBus()
    for a in (valves.inflate_address, valves.deflate_address):
        bus.attach(MockPCF8575(a))
    bank = ValveBank(
        PCF8575(bus, valves.inflate_address, retries=3, retry_delay_s=0),
        PCF8575(bus, valves.deflate_address, retries=3, retry_delay_s=0),
        valves,
    )
    bank.open()
    last_kpa = np.full(10, 101.325)
    for command in commands:
        match command:
            case ("write", states):
                bank.write(states)
            case ("channel", k, state):
                bank.set_channel(k, state)
            case ("guarded", states, kpa):
                last_kpa = np.array(kpa)
                bank.write(guard_states(states, last_kpa, limits))
                for state, p in zip(bank.states, last_kpa, strict=True):
                    assert not (state is ValveState.INFLATE and p >= limits.max_kpa)
                    assert not (state is ValveState.DEFLATE and p <= limits.min_kpa)
            case ("off",):
                bank.all_off()
            case ("nack", n):
                bus.faults.fail_next = n
    bank.close()
    latches = {a: 0xFFFF for a in bus.chips}
    for _, address, data in bus.history:
        latches[address] = data[0] | data[1] << 8
        inflate_open, deflate_open = valve_openings(
            valves, latches[valves.inflate_address], latches[valves.deflate_address]
        )
        assert not np.any(inflate_open & deflate_open)
    # ...and close() leaves every valve shut.
    assert latches == {valves.inflate_address: 0xFFFF, valves.deflate_address: 0xFFFF}
