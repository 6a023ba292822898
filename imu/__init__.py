"""attitude-rig IMU layer: MEMS error-model simulator, datasheet presets, Allan variance, protocol decoders."""
