"""tailctl: control daemon for a pneumatic soft robotic tail."""

__version__ = "0.1.0"
