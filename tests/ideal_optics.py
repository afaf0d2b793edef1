"""An ideal camera and projector for the simulator tests: no noise, no quantization, no dark
level, no non-uniformity, flicker, pixelation or blur of the projector, no shadows — only the
geometry remains (shared by the structured-light, simulator and rig-fidelity tests)."""

from acquisition.simulator import Optics

IDEAL = Optics(
    pixel_pitch_mm=0.2,
    noise_sigma=0.0,
    quantize=False,
    dark_level=0.0,
    dark_fixed_pattern=0.0,
    nonuniformity=0.0,
    flicker=0.0,
    projector_pixel_mm=0.0,
    projector_blur_mm=0.0,
    projector_levels=0,
    fringe_black=0.0,
    shadows=False,
)
