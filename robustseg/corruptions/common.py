"""The 15 common corruptions of the -C benchmarks, through ``imagecorruptions``.

Hendrycks & Dietterich, "Benchmarking Neural Network Robustness to Common Corruptions and
Perturbations" (ICLR 2019) and Michaelis et al., "Benchmarking Robustness in Object Detection:
Autonomous Driving when Winter is Coming" (2019), whose ``imagecorruptions`` package computes
them for images of any size: noise (``gaussian_noise``, ``shot_noise``, ``impulse_noise``),
blur (``defocus_blur``, ``glass_blur``, ``motion_blur``, ``zoom_blur``), weather (``snow``,
``frost``, ``fog``, ``brightness``) and digital (``contrast``, ``elastic_transform``,
``pixelate``, ``jpeg_compression``), at severities 1-5, named as the benchmarks name them.

Each image is converted to uint8 (``round(255 x)``), corrupted by ``imagecorruptions.corrupt``
on the CPU with NumPy's global generator seeded by the image's seed (``seed % 2**32``; the
generator's previous state is restored after), and converted back to the images' dtype and
device: the output equals the reference's for the same seed. The package is an optional
extra (``pip install 'robustseg[corruptions]'``), imported at the first call.
"""

from __future__ import annotations

import threading

import numpy as np
import torch
from torch import Tensor

from robustseg.corruptions import CORRUPTIONS
from robustseg.corruptions._imagecorruptions import load
from robustseg.corruptions.base import Corruption
from robustseg.errors import ConfigError

__all__ = ["COMMON", "ImageCorruption"]

#: The 15 common corruptions, in the benchmarks' order (noise, blur, weather, digital).
COMMON = (
    "gaussian_noise",
    "shot_noise",
    "impulse_noise",
    "defocus_blur",
    "glass_blur",
    "motion_blur",
    "zoom_blur",
    "snow",
    "frost",
    "fog",
    "brightness",
    "contrast",
    "elastic_transform",
    "pixelate",
    "jpeg_compression",
)

#: imagecorruptions draws from NumPy's global generator: one image at a time.
_NUMPY_LOCK = threading.Lock()


def reference_corrupt(image: np.ndarray, name: str, severity: int, seed: int) -> np.ndarray:
    """``imagecorruptions.corrupt`` of one uint8 ``[H, W, 3]`` image, NumPy seeded by ``seed``.

    Args:
        image: the image, uint8, at least 32 x 32 pixels.
        name: one of :data:`COMMON`.
        severity: 1 to 5.
        seed: seeds NumPy's global generator (modulo 2**32); its state is restored after.

    Returns:
        The corrupted uint8 image, same shape.
    """
    package = load()
    with _NUMPY_LOCK:
        state = np.random.get_state()
        try:
            np.random.seed(seed % 2**32)
            return np.asarray(package.corrupt(image, severity=severity, corruption_name=name))
        finally:
            np.random.set_state(state)


class ImageCorruption(Corruption):
    """A common corruption computed by imagecorruptions (CPU, one image at a time).

    Images must be at least 32 x 32 pixels (the reference's limit).
    """

    family = "common"

    def _corrupt(self, images: Tensor, severity: int, seeds: list[int]) -> Tensor:
        height, width = images.shape[-2:]
        if height < 32 or width < 32:
            raise ConfigError(
                f"Expected `images` of at least 32 x 32 pixels for the corruption '{self.name}', "
                f"but got {height} x {width}",
                hint="imagecorruptions works on images of 32 pixels or more per side",
            )
        arrays = (images * 255).round_().clamp_(0, 255).to("cpu", torch.uint8)
        arrays_hwc = arrays.permute(0, 2, 3, 1).numpy()
        out = [
            reference_corrupt(np.ascontiguousarray(image), self.name, severity, seed)
            for image, seed in zip(arrays_hwc, seeds, strict=True)
        ]
        batch = torch.from_numpy(np.stack(out)).permute(0, 3, 1, 2)
        return batch.to(images.device, images.dtype) / 255


def _register(name: str) -> None:
    title = name.replace("_", " ")
    cls = type(
        "".join(part.capitalize() for part in name.split("_")),
        (ImageCorruption,),
        {
            "name": name,
            "__doc__": f"The common corruption {title} (imagecorruptions, severities 1-5).",
            "__module__": __name__,
        },
    )
    CORRUPTIONS.register(name, obj=cls)


for _name in COMMON:
    _register(_name)
