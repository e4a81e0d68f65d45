"""quad-offboard: a MAVLink offboard state-feedback controller for quadrotors.

Data flows one way: wire (link) -> state -> controller -> command -> wire.
"""
__version__ = "0.1.0"
