"""The simulated world: the scripted task, device emulators speaking the real wire protocols,
the fisheye renderer, the Wave tactile emulator and simulated robot episodes."""
