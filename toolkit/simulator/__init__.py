"""Event-camera simulator: a textured 3D room, smooth 6DoF trajectories, ESIM-style events,
intensity frames, people's faces, written in the ECD / DAVIS240C layout (numpy + opencv only).
"""

from toolkit.simulator.simulate import (
                                        PRESETS,
                                        SimConfig,
                                        SimResult,
                                        preset_config,
                                        simulate,
                                        simulate_scene,
                                        write_scene,
)

__all__ = ["PRESETS", "SimConfig", "SimResult", "preset_config",
           "simulate", "simulate_scene", "write_scene"]
