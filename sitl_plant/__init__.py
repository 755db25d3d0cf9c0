"""sitl_plant: a simulated PX4-like quadcopter that flies and talks MAVLink (issue 3)."""
