"""Files and devices: serial IMUs and their emulator, run directories and their frames, recordings."""
