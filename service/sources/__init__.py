"""Live telemetry sources: one async interface (base.Source), pymavlink and MAVSDK implementations."""

from .base import Endpoint, EndpointError, LinkEvent, Received, Source, parse_connect

__all__ = ["Endpoint", "EndpointError", "LinkEvent", "Received", "Source", "parse_connect"]
