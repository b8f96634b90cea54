"""Onboard emitter-localisation service: belief filter, information maps, planning, MAVLink."""

__version__ = "0.1.0"
