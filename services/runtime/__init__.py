"""What every service runs on: the node skeleton, the message codec, the zenoh configuration, the supervisor
of ``rig up`` / ``rig demo``, and the signal-safe stop flag."""
