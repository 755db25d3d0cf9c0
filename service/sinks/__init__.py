"""Sinks: where estimates go (Rerun, CSV/JSON lines, MAVLink out). I/O at the edge of the flow."""
