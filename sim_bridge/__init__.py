"""Simulated autopilot, vehicle, emitter and radio payload, with fault injection.

The package speaks MAVLink 2 only. ``sim_bridge.mav`` sets ``MAVLINK20=1`` before pymavlink is
imported; every module here takes pymavlink through it.
"""
