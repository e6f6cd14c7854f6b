"""brakebench: a hardware-in-the-loop test bench for passive (brake-actuated) haptic devices."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("brakebench")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+source"
