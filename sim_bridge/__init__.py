"""sim_bridge: a simulated quadrotor that speaks MAVLink 2 over UDP like PX4 SITL."""
__version__ = "0.1.0"
