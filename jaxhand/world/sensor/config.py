"""What the simulated RGB-D sensor does to a rendered frame: :class:`SensorConfig` and its presets by name.

Every effect is one parameter, 0 turning it off; :func:`ideal` turns all of them off (MuJoCo's linearized
z-buffer and the rendered colour, exactly as rendered), :func:`kinect_v2` sets each from a published Kinect v2
characterization:

  [F15] P. Fankhauser, M. Bloesch, D. Rodriguez, R. Kaestner, M. Hutter, R. Siegwart, "Kinect v2 for mobile
        robot navigation: evaluation and modeling", ICAR 2015. Empirical axial noise model (indoor)
        sigma_z(z, theta) = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2   [mm; z in m, theta
        in rad, the angle between the surface normal and the viewing ray]: 1.3 mm at 1 m head-on, several mm
        at grazing angles; a lateral noise of about a pixel that depends little on distance or angle.
  [WS16] O. Wasenmuller, D. Stricker, "Comparison of Kinect v1 and v2 depth images in terms of accuracy and
        precision", ACCV workshops 2016. The v2's precision degrades towards the image border and corners;
        a systematic depth offset of millimetres to about two centimetres that depends on range and
        temperature (a depth calibration removes most of it); flying pixels at object boundaries.
  [S15] H. Sarbolandi, D. Lefloch, A. Kolb, "Kinect range sensing: structured-light versus time-of-flight
        Kinect", CVIU 2015. Invalid and mixed ("flying") pixels at depth discontinuities, missing returns at
        grazing incidence, a colour camera registered to depth through a calibrated mapping.

The colour camera's effects (registration to depth, noise, blur, white balance) are not measured in those
papers in a form this model could take over; their values here are of the size the issue names ("a pixel or
two") and of an ordinary consumer camera, and are marked as such.

Not modelled: missing returns on dark or specular surfaces (a rendered frame carries no infrared albedo, and its
rendered luminance holds the scene lights' shadows, which the Kinect's own active illumination does not see),
multipath in concave corners, the temperature drift of the bias, and the sensor's own 512 x 424 resolution
(the frame keeps the size it was rendered at).
"""
from __future__ import annotations

import dataclasses
import math

__all__ = ["SensorConfig", "ideal", "kinect_v2", "PRESETS", "preset", "default_config"]


@dataclasses.dataclass(frozen=True)
class SensorConfig:
    """The simulated sensor; every number 0 (or all-zero) turns its effect off.

    Depth (metres unless named otherwise):
      axial_sigma_mm: (a0, a1, a2), the axial noise's standard deviation at normal incidence,
        ``a0 + a1 z + a2 z^2`` millimetres with z in metres [F15: (1.5, -0.5, 0.3)].
      axial_angle_mm: coefficient c of the incidence term ``c z^1.5 theta^2 / (pi/2 - theta)^2`` added to that
        sigma (millimetres) [F15: 0.1].
      border_noise_gain: sigma is multiplied by ``1 + gain * r^2``, r the distance from the principal point
        over the distance of a corner (0 at the centre, 1 in the corners) [WS16: the v2's standard deviation
        grows towards the corners; 1.0 (twice the centre's in the corners) is our reading of their figure].
      lateral_sigma_px: standard deviation (pixels) of the position each pixel samples its depth from (nearest
        neighbour, independently in u and v) [F15: about a pixel; 0.6 here].
      bias_mm_per_m: a systematic depth offset of ``bias_mm_per_m * z`` millimetres (farther) [WS16: mm to cm,
        calibrated down to a few millimetres; 2.0 here].
      quantization_m: depth is reported in multiples of this [the Kinect v2 SDK's uint16 millimetres: 0.001].
      edge_jump_m: a depth step over this between 4-neighbours is a discontinuity [S15; 0.02].
      edge_band_px: pixels on each side of a discontinuity (and around every pixel without a reading) that
        read 0 or fly [S15, WS16: about a pixel: 1].
      flying_fraction: share of the edge band whose pixels report a depth between the foreground's and the
        background's (uniformly) instead of 0 [S15, WS16: the driver filters most of them; 0.2 here].
      grazing_max_deg: surfaces seen at an incidence angle above this return nothing [S15; F15 measured up to
        about 80 degrees: 80].
      dropout_prob: probability that any pixel reads 0 at random [0.002, the scattered dropouts of a v2 frame].

    Colour (pixels of the frame, 8-bit levels):
      registration_px: the colour image is shifted against the depth by a vector drawn uniformly in a disc of
        this radius, once per frame [the issue: a pixel or two; 1.5].
      blur_sigma_px: Gaussian blur of the colour image [consumer optics and demosaicing; 0.7].
      rgb_noise: standard deviation of additive Gaussian noise, 8-bit levels [2.0].
      white_balance_sd: per-channel gain drawn as ``1 + white_balance_sd * N(0, 1)`` once per frame [0.03].

    name: the preset's name, written to reports and dataset files ("custom" once changed).
    """

    name: str = "ideal"
    axial_sigma_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axial_angle_mm: float = 0.0
    border_noise_gain: float = 0.0
    lateral_sigma_px: float = 0.0
    bias_mm_per_m: float = 0.0
    quantization_m: float = 0.0
    edge_jump_m: float = 0.02
    edge_band_px: int = 0
    flying_fraction: float = 0.0
    grazing_max_deg: float = 90.0
    dropout_prob: float = 0.0
    registration_px: float = 0.0
    blur_sigma_px: float = 0.0
    rgb_noise: float = 0.0
    white_balance_sd: float = 0.0

    def validate(self) -> None:
        """Raises ValueError on a setting out of range."""
        nonneg = ("axial_angle_mm", "border_noise_gain", "lateral_sigma_px", "quantization_m", "edge_band_px",
                  "registration_px", "blur_sigma_px", "rgb_noise", "white_balance_sd")
        for f in nonneg:
            if getattr(self, f) < 0:
                raise ValueError(f"SensorConfig.{f} must be >= 0, got {getattr(self, f)}")
        if len(self.axial_sigma_mm) != 3:
            raise ValueError(f"axial_sigma_mm must be 3 coefficients, got {self.axial_sigma_mm}")
        if int(self.edge_band_px) != self.edge_band_px:
            raise ValueError(f"edge_band_px must be an integer, got {self.edge_band_px}")
        for f in ("flying_fraction", "dropout_prob"):
            if not 0 <= getattr(self, f) <= 1:
                raise ValueError(f"SensorConfig.{f} must be in [0, 1], got {getattr(self, f)}")
        if not 0 < self.grazing_max_deg <= 90:
            raise ValueError(f"grazing_max_deg must be in (0, 90], got {self.grazing_max_deg}")
        if self.edge_jump_m <= 0:
            raise ValueError(f"edge_jump_m must be > 0, got {self.edge_jump_m}")

    @property
    def is_ideal(self) -> bool:
        """True when no effect is on (the frame passes through unchanged)."""
        return dataclasses.replace(self, name="ideal") == ideal()

    def axial_sigma_m(self, z, theta=0.0):
        """Axial standard deviation (metres) at z-depth ``z`` (metres) and incidence ``theta`` (radians) near the
        image centre; NumPy broadcasting. theta is clipped to 85 degrees (the model's term diverges at 90; beyond
        ``grazing_max_deg`` there is no reading anyway)."""
        import numpy as np

        z = np.asarray(z, np.float64)
        th = np.minimum(np.asarray(theta, np.float64), math.radians(85.0))
        a0, a1, a2 = self.axial_sigma_mm
        s = a0 + a1 * z + a2 * z * z + self.axial_angle_mm * z ** 1.5 * th ** 2 / (math.pi / 2 - th) ** 2
        return np.maximum(s, 0.0) * 1e-3


def ideal() -> SensorConfig:
    """Today's perfect frame: every effect off (the rendered arrays pass through bit for bit)."""
    return SensorConfig(name="ideal")


def kinect_v2() -> SensorConfig:
    """The Kinect v2 as the literature measures it (module docstring, each value's source in SensorConfig)."""
    return SensorConfig(name="kinect_v2", axial_sigma_mm=(1.5, -0.5, 0.3), axial_angle_mm=0.1,
                        border_noise_gain=1.0, lateral_sigma_px=0.6, bias_mm_per_m=2.0, quantization_m=0.001,
                        edge_jump_m=0.02, edge_band_px=1, flying_fraction=0.2, grazing_max_deg=80.0,
                        dropout_prob=0.002, registration_px=1.5, blur_sigma_px=0.7, rgb_noise=2.0,
                        white_balance_sd=0.03)


PRESETS = {"ideal": ideal, "kinect_v2": kinect_v2}


def default_config() -> SensorConfig:
    """The evaluation default: :func:`kinect_v2`."""
    return kinect_v2()


def preset(name: str) -> SensorConfig:
    """The preset called ``name`` (one of :data:`PRESETS`). Raises ValueError naming the choices."""
    if name not in PRESETS:
        raise ValueError(f"unknown sensor {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]()
