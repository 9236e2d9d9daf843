"""The collector: towns, routes, simulator backends, the rule-based expert, the infraction monitor and route logs."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("promptdrive")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
