"""UVTA capture appliance.

The bottom layer lives here: the hand vocabulary (`uvta.hand`), the archive format
(`uvta.archive`), the TOML section loader (`uvta.tomlsection`) and the software version
(`uvta.version`). The rooms above it are subpackages: `uvta.drivers`, `uvta.ik`, then
`uvta.capture`, `uvta.calibration`, `uvta.training`, and on top `uvta.sim`, the simulated
world.
"""
