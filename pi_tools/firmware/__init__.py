"""The firmware harness: real PX4 (SIH) and ArduCopter SITL flown by a scripted ground station, with
the daemon listening on the companion port, all inside a private network namespace.

A tool, not the runtime: ``scripts/bench firmware`` and the firmware tests use it. The firmware
itself stays in ``../shared/firmware`` (``FIRMWARE``); nothing of it is in the repository.

- ``sandbox``: the private namespace (loopback only, a private /tmp, its own PIDs) a session runs in;
- ``autopilots``: starting and stopping PX4 SIH and ArduCopter SITL in a fresh working folder;
- ``gcs``: the ground station (pymavlink) that waits for the EKF, arms, takes off, flies, lands;
- ``flights``: flight plans as data (legs, turns, a figure-8, climbs, hovers);
- ``session``: one flight, run inside the namespace: firmware + daemon + ground station, stopped by pid;
- ``grid``: the variations the benchmark flies.
"""
