"""quad-offboard: a MAVLink offboard state-feedback controller for quadrotors.

Data flows one way: wire (link) -> state -> controller -> command -> wire.

The Python API (docs/api.md), what the ``offboard`` commands are built on::

    import offboard
    vehicle = offboard.load_vehicle("configs/x500.toml")       # -> Config
    design = offboard.design_gains(vehicle, "lqi")               # -> Design (K, poles, loops)
    result = offboard.fly("configs/x500.toml", "udpin:0.0.0.0:14540", mode="rates")
    result.exit_code                                             # as `offboard run` exits
    summary = offboard.summarize_log(result.log_dir, ["track"])  # -> FlightSummary

The names load on first use (PEP 562), so ``import offboard`` itself stays light.
"""
__version__ = "0.1.0"

# public name -> (module, attribute); stable from 0.1 on
_API = {
    "load_vehicle": ("offboard.api", "load_vehicle"),
    "design_gains": ("offboard.api", "design_gains"),
    "fly": ("offboard.api", "fly"),
    "read_log": ("offboard.api", "read_log"),
    "summarize_log": ("offboard.api", "summarize_log"),
    "Config": ("offboard.config", "Config"),
    "ConfigError": ("offboard.config", "ConfigError"),
    "Design": ("offboard.design", "Design"),
    "FlightResult": ("offboard.flight", "FlightResult"),
    "ExitReason": ("offboard.flight", "ExitReason"),
    "LogData": ("offboard.logs", "LogData"),
    "FlightSummary": ("offboard.logs", "FlightSummary"),
    "SitlInstance": ("offboard.sitl", "SitlInstance"),
}
__all__ = ["__version__", *_API]


def __getattr__(name: str):
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'offboard' has no attribute {name!r}") from None
    import importlib
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_API))
