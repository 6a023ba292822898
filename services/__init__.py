"""attitude-rig services: the only layer that touches zenoh, serial ports, cameras, processes, the clock."""
