"""attitude-rig vision layer: cameras, aircraft model, renderer and two-camera attitude estimators."""
