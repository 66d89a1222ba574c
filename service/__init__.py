"""The live runtime of icnn-mpc: everything that touches the world (broker, clock, disk, HTTP)."""
