"""One rendered frame through the sensor: :func:`apply` corrupts a
:class:`~jaxhand.world.scene.RenderOutput`'s depth and colour and names the sensor on it."""
from __future__ import annotations

import dataclasses

import numpy as np

from jaxhand.world.sensor.colour import corrupt_colour
from jaxhand.world.sensor.config import SensorConfig, preset
from jaxhand.world.sensor.depth import corrupt_depth

__all__ = ["apply", "frame_seed", "SENSOR_STREAM"]

SENSOR_STREAM = 0x5E45
"""Appended to a scene's seed words for its sensor draws, so that they never share a stream with the scene's."""


def frame_seed(seed: int, index: int) -> list[int]:
    """The sensor seed of scene ``index`` of ``seed`` (scenes use ``default_rng([seed, index])``)."""
    return [int(seed), int(index), SENSOR_STREAM]


def apply(frame, sensor: SensorConfig | str, seed):
    """``frame`` (a RenderOutput) as the sensor reports it.

    Args:
      frame: a :class:`jaxhand.world.scene.RenderOutput` (rendered, perfect).
      sensor: a SensorConfig or a preset's name.
      seed: anything ``numpy.random.default_rng`` takes (an int, a list of ints, a Generator); the same seed,
        sensor and frame give the same output, bit for bit. Depth draws come first, so the colour settings do
        not change the depth.

    Returns: a new RenderOutput: ``depth`` and ``rgb`` corrupted, ``sensor`` set to the config's name,
    ``registration_px`` the colour's shift against the depth; ``segmentation``, intrinsics and pose stay the
    rendered truth. An ideal sensor returns the same arrays (only ``sensor`` named).

    Raises: ValueError on an unknown preset name or a bad config.
    """
    cfg = preset(sensor) if isinstance(sensor, str) else sensor
    rng = np.random.default_rng(seed)
    depth = corrupt_depth(frame.depth, frame.intrinsics, cfg, rng)
    rgb, shift = corrupt_colour(frame.rgb, cfg, rng)
    return dataclasses.replace(frame, rgb=rgb, depth=depth, sensor=cfg.name,
                               registration_px=tuple(round(float(v), 4) for v in shift))
