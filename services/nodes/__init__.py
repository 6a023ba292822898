"""The services (``rig service sim|imu|vision|fusion``): each one a :class:`services.runtime.node.Node`."""
