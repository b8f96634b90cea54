"""Simulated autopilot, vehicle, emitter and radio payload, with fault injection.

The package speaks MAVLink 2 only, through the service's own MAVLink setup (``onboard.mavlink``,
by way of ``sim_bridge.mav``).
"""
