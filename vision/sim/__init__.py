"""The rig simulator's vision side: the procedural Hawk model, its mesh building and textures, the wind-tunnel
scene and the headless OpenGL renderer of the camera images. Nothing here is used by the estimators."""
