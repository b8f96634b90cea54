"""Simulated autopilot, vehicle, emitter and radio payload speaking MAVLink 2."""
