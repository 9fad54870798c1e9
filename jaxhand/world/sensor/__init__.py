"""The simulated RGB-D sensor: what a Kinect v2 does to a perfect rendered frame (depth noise, dropouts, flying
pixels, bias, colour misregistration, noise and blur). :mod:`.config` the parameters and their sources,
presets ``ideal`` and ``kinect_v2``; :mod:`.depth` and :mod:`.colour` the effects; :mod:`.frame` applies them to a
:class:`jaxhand.world.scene.RenderOutput`.
"""
from jaxhand.world.sensor import colour, config, depth, frame  # noqa: F401
from jaxhand.world.sensor.colour import corrupt_colour
from jaxhand.world.sensor.config import PRESETS, SensorConfig, default_config, ideal, kinect_v2, preset
from jaxhand.world.sensor.depth import corrupt_depth
from jaxhand.world.sensor.frame import apply, frame_seed

__all__ = ["colour", "config", "depth", "frame", "corrupt_colour", "corrupt_depth", "PRESETS", "SensorConfig",
           "default_config", "ideal", "kinect_v2", "preset", "apply", "frame_seed"]
