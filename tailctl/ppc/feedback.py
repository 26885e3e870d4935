"""Task-space feedback: the PPC looks at where the tip is.

The nets are an open-loop chain: whatever they get wrong about this tail (model error, the
bang-bang controller's damping of the pressure swing, a lag that differs from the aimed
look-ahead, drift) passes straight into the trajectory. Measured on the twin, the achieved
path of the open-loop PPC is close to an affine image of the target — shrunk by 10–20 %,
turned by the residual lag, offset by a few mm — and an affine fit of it leaves 1–2 mm. So
the feedback identifies the whole chain online as

    y_j ≈ A c_j + b

(``c_j`` the corrected target the PPC aimed at tick ``j``, ``y_j`` the tip at tick ``j``) and
inverts it for the next aims: ``c = A⁻¹ (T − b)``. That is feedforward through an identified
model, not a high-gain loop, so it is not limited by the loop's lag (≈ 10 ticks), and the
parameters move slowly (a Kalman filter on a random walk, pulled back towards the identity so
unexcited directions cannot wander; pulled less when it learns from mocap, the truth, than
from the estimate, whose own errors the pull keeps from being learned as the tail's). A
velocity (lead) term was tried as well and measured worse: the look-ahead already aims at the
right tick, and a lead term kicks at every corner.

``y`` is the mocap tip while it is fresh (a lab's camera), otherwise the FK estimate from the
measured pressures (on the quadruped). The estimate cannot see the nets' own model error, so
while mocap runs the difference mocap − estimate is tracked, and the estimate is corrected by
it after mocap drops out: the hand-over keeps what mocap taught instead of jumping. When the
camera sees the tail ring and the estimate is otherwise right (models trained on this tail),
the feedback learns from the estimate with the camera's offset instead of from the frames
(`tailctl.ppc.camera_check`).

The model is learned from every tick's pair (aim, tip) until the loop rings: on a lightly
damped tail the tip's ringing moves the model, whose aims feed it back, and with a camera
and another tail's models the loop sustained 11–17 mm RMS at the tail's mode (continuum tails
3 and 7). A loop whose innovation stays loud above ≈ 3 Hz for 2 s has rung; from then on it
learns from the pairs low-passed (aim and tip alike, so the affine fit is unchanged), which
no longer carry the mode (`FeedbackTuning.ring_mm`), and the aims' correction goes through
a notch at the loop's oscillation (`tailctl.ppc.notch`).

On a path that repeats, `tailctl.ppc.laps` adds what the affine model cannot represent: a
correction per phase of the lap, learned from the earlier laps' error (``laps``).

A chain whose gain is well below one (another mechanism on the twin's models: 0.44–0.6) needs
aims twice the target and more, far outside what the IK was trained on, where its pressures
stop following its trend. Once the model's own aim has been further than ``max_mm`` from its
target for 2 s in a row, by 12 mm on average (a twin tail near its airflow limit strays a few
mm beyond at speed), the tail needs reach: from then on an aim may go ``reach_step_mm``
further from its target, the IK is given the part within ``max_mm``, and the rest (`beyond`)
goes on in pressure space along the IK's linear trend (`tailctl.ppc.reach`, applied by the
pipeline). Each time the model's aim is as long and as far past the new bound, at a speed
well inside the airflow limit, the bound steps up again, to ``reach_mm`` at most. A twin
tail's model stays within the bound, bar a start's transient of about a second.

Scalar arithmetic, a few 3-vector products a tick; the daemon's limits still clamp every
set-point, and the correction itself is bounded (`FeedbackTuning.max_mm`, ``reach_mm``).

What is learned of the tail (`Learned`: the model, its covariance, the hand-over offset, the
two flags) is
kept across starts by `tailctl.ppc.feedback_state`; what is learned of a path (the lap
corrections, the aims in flight) is not.
"""

from __future__ import annotations

import math

import numpy as np

from tailctl.ppc.camera_check import CameraCheck
from tailctl.ppc.feedback_tuning import FeedbackTuning
from tailctl.ppc.highpass import HighPass
from tailctl.ppc.laps import LapLearner
from tailctl.ppc.learned import SCALE, Learned
from tailctl.ppc.notch import Notch
from tailctl.ppc.reach_bound import ReachBound

#: What the daemon can be told (``ppc.feedback``) and what can be in effect.
SETTINGS = ("auto", "off", "estimate", "mocap")
SOURCES = ("off", "estimate", "mocap")  # also the feedback variants of every evaluation
#: A mocap frame further than this from the last accepted one (within `JUMP_WINDOW_S`) is a
#: wrong marker or a swap, not the tip: it is dropped, never followed.
MAX_JUMP_MM = 50.0
JUMP_WINDOW_S = 0.25
_HISTORY = 128  # ticks of aims kept for pairing (≫ the lag plus the mocap latency)


#: A `Learned` as the tick reads it: the model pair, the hand-over offset, ringing, reach.
_Restored = tuple[tuple[list[float], list[float]], tuple[float, float], bool, float]


def bounded(ty: float, tz: float, cy: float, cz: float, max_mm: float) -> tuple[float, float]:
    """The aim (cy, cz) drawn back along its line to at most ``max_mm`` from the target."""
    size = math.hypot(cy - ty, cz - tz)
    if size <= max_mm:
        return cy, cz
    k = max_mm / size
    return ty + (cy - ty) * k, tz + (cz - tz) * k


class TipFeedback:
    """The online model of the chain, its inversion, and the choice of measurement."""

    def __init__(
        self,
        setting: str = "auto",
        tuning: FeedbackTuning | None = None,
        mocap_timeout_ticks: int = 5,
        period_s: float = 0.02,
        laps: LapLearner | None = None,
    ) -> None:
        if setting not in SETTINGS:
            raise ValueError(f"feedback {setting!r}: expected one of {', '.join(SETTINGS)}")
        self.setting = setting
        self.tuning = tuning or FeedbackTuning()
        self.mocap_timeout_ticks = mocap_timeout_ticks
        #: Learning per lap on a repeating path (`tailctl.ppc.laps`), on top of the model.
        self.laps = laps
        self._jump_ticks = max(1, round(JUMP_WINDOW_S / period_s))
        self.mocap_accepted = 0
        self.mocap_dropped: dict[str, int] = {"non-finite": 0, "workspace": 0, "jump": 0}
        # Plain floats, not numpy: a handful of 3-vector products a tick cost several times
        # less as scalar arithmetic (`tailctl bench ppc`: the feedback's share of the tick).
        # theta, row-major 3 × 2: rows the regressors (c_y, c_z, 1), columns the outputs.
        # theta with its covariance (row-major 3 × 3) as one pair, replaced whole on every
        # update, so another thread (`learned`, the state file's writer) never reads the
        # theta of one update with the covariance of the next.
        p0 = self.tuning.prior
        self._model: tuple[list[float], list[float]] = (
            [1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [p0, 0.0, 0.0, 0.0, p0, 0.0, 0.0, 0.0, p0],
        )
        self._aims: list[tuple[float, float]] = [(0.0, 0.0)] * _HISTORY  # by aim tick
        self._aimed = [-1] * _HISTORY  # which tick each row is for
        self._targets: list[tuple[float, float]] = [(0.0, 0.0)] * _HISTORY
        self._clipped = [False] * _HISTORY
        self._est: list[tuple[float, float]] = [(0.0, 0.0)] * _HISTORY
        self._est_tick = [-1] * _HISTORY
        self._mocap_at = -(1 << 62)  # tick of arrival of the last accepted frame
        self._now = 0  # the newest tick seen
        self._mocap_last = (0.0, 0.0)
        self._offset = (0.0, 0.0)  # mocap − estimate, for the hand-over
        #: Whether, in ``auto``, the frames or the estimate they calibrate are learned from.
        self.camera = CameraCheck()
        # The ringing detector: its high-pass, then the power and the ticks it has been loud.
        # Then the two-stage low-pass of the pairs (f0, f1, y, z twice) with its last tick.
        self._ring_pass = HighPass(self.tuning.ring_smooth)
        self._ring = [0.0, 0.0]
        self._ringing = False
        self._notch = Notch(self.tuning.notch_hz, self.tuning.notch_q, period_s)
        self._listened = -1  # the newest tick the detector heard
        self._smooth = [0.0] * 8
        self._smooth_tick = -2
        self._smooth_n = 0
        #: How far an aim may go from its target: further once the tail needs reach.
        self.reach_bound = ReachBound(self.tuning, period_s)
        #: The part of the last aim past ``max_mm``: it goes on in pressure space.
        self.beyond: tuple[float, float] = (0.0, 0.0)
        # A `Learned` to take up at the next reset, as the lists and tuple the tick reads.
        self._restore: _Restored | None = None

    # ------------------------------------------------------------------ aiming

    @property
    def source(self) -> str:
        """The measurement in effect now: off, estimate or mocap."""
        if self.setting == "off":
            return "off"
        fresh = self._now - self._mocap_at <= self.mocap_timeout_ticks
        if self.setting == "mocap":
            return "mocap" if fresh else "off"
        if self.setting == "estimate":
            return "estimate"
        return "mocap" if fresh else "estimate"

    def learned(self) -> Learned:
        """What is learned of the tail now. Safe from another thread: the tick replaces the
        model pair and the offset tuple on every update, never changes one in place."""
        theta, cov = self._model
        reach = self.reach_bound.kept_mm
        return Learned(tuple(theta), tuple(cov), self._offset, self._ringing, reach)

    def restore(self, learned: Learned) -> None:
        """Go on from ``learned`` (checked by `implausible`) instead of the identity; only
        while no tick runs (before the loop starts)."""
        self._model = (list(learned.theta), list(learned.cov))
        self._offset = learned.handover_mm
        self._ringing = learned.ringing
        self.reach_bound.restore(learned.reach_mm)

    def restore_at_reset(self, learned: Learned) -> None:
        """`restore` at the next `reset` (the daemon resets on resume), from another thread:
        the model never changes under a path in flight."""
        self._restore = (
            (list(learned.theta), list(learned.cov)),
            learned.handover_mm,
            learned.ringing,
            learned.reach_mm,
        )

    def reset(self) -> None:
        """A pause or a gap: the aims no longer continue; what was learned of the tail stays
        (or what `restore_at_reset` handed over replaces it), what was learned of the path (the
        lap corrections) does not."""
        if self._restore is not None:
            restored, self._restore = self._restore, None
            self._model, self._offset, self._ringing, reach_mm = restored
            self.reach_bound.restore(reach_mm)
        self.reach_bound.reset()
        self.beyond = (0.0, 0.0)
        self.camera.reset()
        self._notch.reset()
        self._aimed = [-1] * _HISTORY
        self._est_tick = [-1] * _HISTORY
        if self.laps is not None:
            self.laps.reset()

    def aim(self, tick: int, target: np.ndarray) -> np.ndarray:
        """The corrected target for the aim at ``tick`` (the tick the tip should be there), for
        the IK; what goes on in pressure space is left in `beyond`.

        Scalar arithmetic on purpose: on 2-vectors it is several times cheaper than numpy
        calls, and this runs on the tick before the valve write.
        """
        ty, tz = target.tolist()
        cy, cz = ty, tz
        on = self.source != "off"
        tuning = self.tuning
        reach = self.reach_bound
        bound = reach.bound
        if on:
            # theta rows are the regressors (c_y, c_z, 1), its columns the outputs (y, z).
            a00, a10, a01, a11, o0, o1 = self._model[0]
            ry, rz = ty - o0 * SCALE, tz - o1 * SCALE
            det = a00 * a11 - a01 * a10
            if det > 0.1:  # an inversion that would amplify tenfold is not trusted
                cy, cz = (a11 * ry - a01 * rz) / det, (a00 * rz - a10 * ry) / det
            # `bounded`, written out: its size is also what reach watches.
            dy, dz = cy - ty, cz - tz
            size = math.hypot(dy, dz)
            if size > bound or reach.beyond_ticks:
                reach.watch(tick, ty, tz, size)
            if size > bound:
                k = bound / size
                cy, cz = ty + dy * k, tz + dz * k
        row = tick % _HISTORY
        # The model's regressor is its own aim: the lap correction is what it cannot represent.
        self._aims[row] = (cy / SCALE, cz / SCALE)
        self._aimed[row] = tick
        self._targets[row] = (ty, tz)
        self._clipped[row] = False
        if self.laps is not None:
            dy, dz = self.laps.correction(tick, (ty, tz))
            if (dy or dz) and on:
                cy, cz = bounded(ty, tz, cy + dy, cz + dz, bound)
        if self._ringing and on:
            dy, dz = self._notch.step(cy - ty, cz - tz)
            cy, cz = bounded(ty, tz, ty + dy, tz + dz, bound)
        if bound > tuning.max_mm:
            iy, iz = bounded(ty, tz, cy, cz, tuning.max_mm)
            self.beyond = (cy - iy, cz - iz)
            cy, cz = iy, iz
        return np.array((cy, cz))

    @property
    def reach(self) -> bool:
        """The tail needs reach: aims past ``max_mm`` go on in pressure space (`beyond`)."""
        return self.reach_bound.bound > self.tuning.max_mm

    def clipped(self, tick: int) -> None:
        """The aim at ``tick`` needed a set-point beyond a pressure limit: the tip could not
        follow it, and the model must not learn that the tail cannot move."""
        self._clipped[tick % _HISTORY] = True
        if self.laps is not None:
            self.laps.clipped(tick)

    # --------------------------------------------------------------- observing

    def observe(self, tick: int, estimate: np.ndarray) -> None:
        """The FK estimate for ``tick`` (the current tick); learns from it unless mocap is in
        effect."""
        self._now = tick
        ey, ez = estimate.tolist()
        if not (math.isfinite(ey) and math.isfinite(ez)):
            return
        row = tick % _HISTORY
        self._est[row] = (ey, ez)
        self._est_tick[row] = tick
        source = self.source
        if source == "estimate" or (source == "mocap" and self.camera.use_estimate):
            oy, oz = self._offset if source == "estimate" else self.camera.offset
            y, z = ey + oy, ez + oz
            self._learn(tick, y, z, self.tuning.leak, self.tuning.noise)
            if self.laps is not None:
                self.laps.learn(tick, (y, z))

    def mocap(self, tick: int, yz: np.ndarray, now: int) -> None:
        """A mocap frame of the tip as it was at ``tick`` (arrival minus latency), arriving
        at tick ``now``. Implausible frames are dropped and counted."""
        self._now = max(self._now, now)
        y, z = float(yz[0]), float(yz[1])
        if not (math.isfinite(y) and math.isfinite(z)):
            self.mocap_dropped["non-finite"] += 1
            return
        if math.hypot(y, z) > self.tuning.workspace_mm:
            self.mocap_dropped["workspace"] += 1
            return
        recent = now - self._mocap_at <= self._jump_ticks
        last = self._mocap_last
        if recent and math.hypot(y - last[0], z - last[1]) > MAX_JUMP_MM:
            self.mocap_dropped["jump"] += 1
            return
        self.mocap_accepted += 1
        self._mocap_at, self._mocap_last = now, (y, z)
        row = tick % _HISTORY
        if self._est_tick[row] == tick:
            (ey, ez), (oy, oz), h = self._est[row], self._offset, self.tuning.handover
            self._offset = (oy + h * (y - ey - oy), oz + h * (z - ez - oz))
            if self.setting == "auto":
                self.camera.frame(y - ey, z - ez)
        if self.camera.use_estimate:
            return  # `observe` learns from the estimate this frame calibrates
        if self.setting in ("auto", "mocap"):
            self._learn(tick, y, z, self.tuning.mocap_leak, self.tuning.mocap_noise)
            if self.laps is not None:
                self.laps.learn(tick, (y, z))

    @property
    def ringing(self) -> bool:
        """The loop has rung on this tail: the model learns from low-passed pairs."""
        return self._ringing

    def _learn(self, tick: int, y: float, z: float, leak: float, noise: float) -> None:
        """Learn from the pair (aim at ``tick``, tip (y, z)): itself, or once the loop has
        rung, its low-passed form."""
        row = tick % _HISTORY
        if self._aimed[row] != tick or self._clipped[row]:
            self._smooth_tick = -2  # the low-pass restarts after the gap or the clipped aim
            return  # no aim for that tick (a gap, too long ago), or one the tail could not follow
        f0, f1 = self._aims[row]  # the regressor is (f0, f1, 1)
        if self.reach_bound.listening:
            ty, tz = self._targets[row]
            self.reach_bound.error(tick, (y - ty) ** 2 + (z - tz) ** 2)
        y, z = y / SCALE, z / SCALE
        if self._ringing:
            self._learn_smoothed(tick, f0, f1, y, z)
            return
        ey, ez = self._update(f0, f1, y, z, leak, noise)
        if tick > self._listened:
            self._listened = tick
            self._listen(ey, ez)

    def _learn_smoothed(self, tick: int, f0: float, f1: float, y: float, z: float) -> None:
        """One step of the two-stage low-pass of the pairs a tick (up to three missing ticks
        are filled with this pair, a longer gap restarts it), and once it has settled, learning
        from its output."""
        last = self._smooth_tick
        if tick <= last:
            return  # a second frame of a tick already in the low-pass
        s = self._smooth
        steps = tick - last
        if steps > 4:
            self._smooth = s = [f0, f1, y, z, f0, f1, y, z]
            self._smooth_n, steps = 0, 1
        a = self.tuning.smooth
        for _ in range(steps):
            for i, v in enumerate((f0, f1, y, z)):
                s[i] += a * (v - s[i])
                s[i + 4] += a * (s[i] - s[i + 4])
        self._smooth_tick = tick
        self._smooth_n += 1
        if self._smooth_n >= self.tuning.smooth_settle:
            self._update(s[4], s[5], s[6], s[7], self.tuning.smooth_leak, self.tuning.noise)

    def _listen(self, ey: float, ez: float) -> None:
        """The ringing detector: the RMS over ≈ 1 s of the innovation (``ey``, ``ez``, in units
        of `SCALE`), high-passed twice."""
        r = self._ring
        hy, hz = self._ring_pass.step(ey, ez)
        r[0] += 0.02 * (hy * hy + hz * hz - r[0])
        loud = r[0] * SCALE * SCALE > self.tuning.ring_mm * self.tuning.ring_mm
        r[1] = r[1] + 1.0 if loud else 0.0
        if r[1] >= self.tuning.ring_ticks:
            self._ringing = True

    def _update(
        self, f0: float, f1: float, y: float, z: float, leak: float, noise: float
    ) -> tuple[float, float]:
        """One Kalman step of theta on the regressor (f0, f1, 1) and the tip (y, z), in units
        of `SCALE`; returns the innovation (the tip less the model's prediction before it)."""
        t, c = self._model
        k0 = c[0] * f0 + c[1] * f1 + c[2]  # cov · phi
        k1 = c[3] * f0 + c[4] * f1 + c[5]
        k2 = c[6] * f0 + c[7] * f1 + c[8]
        inv = 1.0 / (noise + f0 * k0 + f1 * k1 + k2)
        g0, g1, g2 = k0 * inv, k1 * inv, k2 * inv  # the gain
        t00, t01, t10, t11, t20, t21 = t
        ey = y - (f0 * t00 + f1 * t10 + t20)
        ez = z - (f0 * t01 + f1 * t11 + t21)
        # The update, then towards the prior: A ← A + leak (I − A), the offsets towards zero.
        keep = 1.0 - leak
        a00 = (t00 + g0 * ey) * keep + leak
        a01 = (t01 + g0 * ez) * keep
        a10 = (t10 + g1 * ey) * keep
        a11 = (t11 + g1 * ez) * keep + leak
        b0 = (t20 + g2 * ey) * keep
        b1 = (t21 + g2 * ez) * keep
        # A gain beyond what a chain can be is moved back, and the offset takes up the
        # difference at this aim, so the model still predicts this tip as the update had it.
        # Comparisons, not min/max calls: this runs every tick (`tailctl bench ppc`).
        lo, hi = self.tuning.gain_range
        cross = self.tuning.max_cross
        if not lo <= a00 <= hi:
            edge = lo if a00 < lo else hi
            b0 += (a00 - edge) * f0
            a00 = edge
        if not lo <= a11 <= hi:
            edge = lo if a11 < lo else hi
            b1 += (a11 - edge) * f1
            a11 = edge
        if not -cross <= a10 <= cross:
            edge = -cross if a10 < 0.0 else cross
            b0 += (a10 - edge) * f1
            a10 = edge
        if not -cross <= a01 <= cross:
            edge = -cross if a01 < 0.0 else cross
            b1 += (a01 - edge) * f0
            a01 = edge
        q = self.tuning.process
        # Symmetric by construction: the upper triangle, mirrored.
        c00, c11, c22 = c[0] - g0 * k0 + q, c[4] - g1 * k1 + q, c[8] - g2 * k2 + q
        c01, c02, c12 = c[1] - g0 * k1, c[2] - g0 * k2, c[5] - g1 * k2
        cov = [c00, c01, c02, c01, c11, c12, c02, c12, c22]
        self._model = ([a00, a01, a10, a11, b0, b1], cov)
        return ey, ez

    @property
    def learns_from(self) -> str:
        """The tip the model learns from now: `source`, or estimate+mocap (the estimate with
        the camera's offset, `tailctl.ppc.camera_check`); `tailctl status`'s ``in_effect``."""
        source = self.source
        return "estimate+mocap" if source == "mocap" and self.camera.use_estimate else source

    def figures(self) -> dict[str, object]:
        """For `tailctl status`: the model and the mocap counts."""
        t00, t01, t10, t11, t20, t21 = self._model[0]
        out: dict[str, object] = {
            "gain": [[round(t00, 3), round(t10, 3)], [round(t01, 3), round(t11, 3)]],
            "offset_mm": [round(t20 * SCALE, 2), round(t21 * SCALE, 2)],
            "handover_mm": [round(v, 2) for v in self._offset],
            "ringing": self._ringing,
            "reach_mm": round(self.reach_bound.bound, 1) if self.reach else None,
            "laps": None if self.laps is None else self.laps.figures(),
            "mocap_accepted": self.mocap_accepted,
        }
        # Only what happened, as the net's counters: STATUS is one datagram.
        dropped = {k: n for k, n in self.mocap_dropped.items() if n}
        if dropped:
            out["mocap_dropped"] = dropped
        camera = self.camera.rms()
        if camera is not None:
            out["camera_mm"] = [round(v, 2) for v in camera]  # ringing, drift
        return out
