"""The benchmarked kernels (:data:`KERNELS`): label, source, what bounds them, their bytes and
memory models and the case that sets them up."""

from dataclasses import dataclass
from typing import Callable

from scripts.bench.cases import (
    setup_carre,
    setup_four_step,
    setup_lambertian,
    setup_lsq,
    setup_select,
    setup_unwrap,
    setup_ward_fit,
    setup_ward_search,
    setup_ward_search_per_pixel,
)
from scripts.bench.cases_fusion import (
    setup_color,
    setup_fried,
    setup_fusion_lsq,
    setup_fusion_sweep,
)
from scripts.bench.common import N_AZIMUTHS, N_LEVELS, N_LIGHTS


@dataclass(frozen=True)
class KernelSpec:
    label: str
    module: str
    bound: str
    """``memory`` (the copy-bandwidth target applies) or ``compute``."""
    bound_reason: str
    bytes_model: str
    bytes_per_pixel: int
    memory_per_pixel: float
    """Estimated peak bytes per frame pixel of the whole case: scene build (the Ward scene's
    float64 rendering dominates its kernels), inputs, outputs, kernel temporaries; from the RSS
    increases measured at 1.3 Mpx, rounded up."""
    numpy_memory_per_pixel: float
    """Further bytes per numpy pixel (the numpy version's temporaries)."""
    setup: Callable


K, L, A = N_LIGHTS, N_LEVELS, N_AZIMUTHS
KERNELS = {
    "lambertian": KernelSpec(
        "Lambertian solve",
        "kernels/lambertian.py",
        "memory",
        f"{K * 4 + 25} B and a 3x3 solve per pixel: far below the CPU's flop-per-byte balance",
        f"K*4 read (K = {K} images) + 25 written (normals 12, albedo 4, n_used 4, valid 1, "
        "residual 4)",
        K * 4 + 25,
        400,
        600,
        setup_lambertian,
    ),
    "ward_fit": KernelSpec(
        "Ward BRDF fit",
        "kernels/ward/fit.py",
        "compute",
        "~40 reductions over the fitted pixels, each K model evaluations (exp, sqrt) per pixel",
        f"K*4 images + 12 normals + 1 valid read once per frame pixel (K = {K}); the fit's "
        "repeated passes over its compact copy are not counted",
        K * 4 + 13,
        1300,
        7000,
        setup_ward_fit,
    ),
    "ward_search": KernelSpec(
        "Ward normal search (global)",
        "kernels/ward/search.py",
        "compute",
        f"{640} grid candidates x K multiply-adds plus 8 LM steps per pixel",
        f"K*4 images + 12 start normals + 1 valid read; normals 12, albedo 4, psi 4, n_used 4, "
        f"valid 1 written (K = {K})",
        K * 4 + 13 + 25,
        1300,
        50_000,
        setup_ward_search,
    ),
    "ward_search_per_pixel": KernelSpec(
        "Ward normal search (per-pixel)",
        "kernels/ward/search.py",
        "compute",
        "as the global search, with a closed-form diffuse coefficient per candidate",
        "as ward_search",
        K * 4 + 13 + 25,
        1300,
        50_000,
        setup_ward_search_per_pixel,
    ),
    "carre": KernelSpec(
        "Carré phase",
        "kernels/structured_light/carre.py",
        "memory",
        "one atan2 and two square roots for 33 B per pixel",
        "4 frames x 4 read + phase 4, modulation 4, mean 4, ratio 4, saturated 1 written",
        33,
        200,
        150,
        setup_carre,
    ),
    "four_step": KernelSpec(
        "4-step phase (phase only)",
        "kernels/structured_light/phase.py",
        "memory",
        "one atan2 for 20 B per pixel",
        "4 frames x 4 read + phase 4 written",
        20,
        120,
        100,
        setup_four_step,
    ),
    "lsq": KernelSpec(
        "N-step least-squares phase (N = 4, as the pipeline runs it)",
        "kernels/structured_light/phase.py",
        "memory",
        "one atan2, a square root and 12 multiply-adds for 28 B per pixel",
        "4 frames x 4 read + phase 4, modulation 4, mean 4 written",
        28,
        130,
        100,
        setup_lsq,
    ),
    "unwrap": KernelSpec(
        "Temporal unwrapping",
        "kernels/structured_light/unwrap.py",
        "memory",
        "a few flops per level for 4 B per level",
        f"L*4 read (L = {L} levels) + unwrapped 4, order_error 1, max_disagreement 4, "
        "first_error_level 4 written",
        L * 4 + 13,
        200,
        200,
        setup_unwrap,
    ),
    "select": KernelSpec(
        "Multi-azimuth selection",
        "kernels/structured_light/select.py",
        "memory",
        f"O(A^2) = {A * A} comparisons for {8 * A + 16} B per pixel: about the CPU's balance, "
        "below a GPU's",
        f"A*4 heights + A*4 weights read (A = {A}) + height 4, n_agree 4, n_valid 4, "
        "uncertainty 4 written",
        8 * A + 16,
        350,
        1000,
        setup_select,
    ),
    "fried": KernelSpec(
        "Fried block start",
        "kernels/fusion/fried.py",
        "memory",
        "a fixed 16 x 42 matrix-vector product per 4 x 4 block (~40 multiply-adds per pixel) "
        "for 17 B per pixel",
        "slopes 8 + usable 1 + h_SL 4 read, h0 4 written (the kernel's block-shape map written "
        "and read back by the host pass is not counted)",
        17,
        400,
        400,
        setup_fried,
    ),
    "fusion_sweep": KernelSpec(
        "Fusion sweep (paper)",
        "kernels/fusion/paper_kernels.py",
        "memory",
        "a 9-point stencil (neighbours from cache) and ~30 flops for 17 B per pixel",
        "h 4 + b 4 + h_SL 4 + flags 1 read, h_next 4 written",
        17,
        400,
        400,
        setup_fusion_sweep,
    ),
    "fusion_lsq": KernelSpec(
        "Fusion, least squares (lsq)",
        "kernels/fusion/lsq.py",
        "compute",
        "an iterative solver: each conjugate-gradient iteration passes over the map about 14 "
        "times (multigrid V-cycle, operator, updates), plus set-up and normals",
        "normals 12 + h_SL 4 + uncertainty 4 + valid 1 read, height 4 + normals 12 written "
        "(once; the solver's passes are not counted)",
        37,
        400,
        3000,
        setup_fusion_lsq,
    ),
    "color": KernelSpec(
        "Colour map",
        "kernels/color.py",
        "memory",
        "a sum over azimuths and one division per pixel (numpy)",
        f"3*A*4 read (red, green, blue stacks, A = {A}) + albedo 4 read + RGB 12 written",
        12 * A + 16,
        300,
        0,
        setup_color,
    ),
}
"""The benchmarked kernels, in the order they run."""
