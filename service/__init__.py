"""pi-observer: the companion-computer service (daemon, replay, paper reproduction)."""

__version__ = "0.1.0"
