"""Images per second per corruption and severity: imagecorruptions vs kornia/torch versions.

For every entry of ``CORRUPTIONS`` (the 15 common ones through imagecorruptions, on the CPU,
one image at a time; the ``robot:*`` ones batched in kornia/torch) and every severity, one
batch of ``--images`` synthetic-indoor scenes at ``--size`` px (default 64 at 128 px) is
corrupted after a warm-up call and timed (best of ``--repeats``). ``glass_blur`` (a Python
loop over every pixel in the reference) runs on ``--glass-images`` of them.

For the common corruptions where a kornia/torch equivalent exists, the equivalent is timed on
the same batch and compared with the reference's output at each severity:

- ``gaussian_noise``: ``x + sigma * randn`` (torch), the reference's sigmas;
- ``brightness``: kornia ``rgb_to_hsv``, ``V + c``, ``hsv_to_rgb``;
- ``contrast``: ``(x - mean) * c + mean`` per image and channel (torch);
- ``defocus_blur``: the reference's own disk kernel through ``kornia.filters.filter2d``;
- ``motion_blur``: ``kornia.filters.motion_blur`` with kernel ``2 * radius + 1`` (a box
  kernel centred on the pixel; the reference's is one-sided and Gaussian-weighted);
- ``jpeg_compression``: ``kornia.enhance.jpeg_codec_differentiable`` at the same qualities.

Agreement is the mean absolute difference (pixel values in [0, 1]) and the PSNR between the
two outputs; for the noise, whose draws differ, the difference of the damage (mean absolute
difference to the clean images) instead. The reference's uint8 truncation is applied to both.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/corruptions.py
    .venv/bin/python benchmarks/corruptions.py --device cuda --json corruptions.json
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from collections.abc import Callable
from typing import Any

import torch

from robustseg import DATASETS
from robustseg.corruptions import CORRUPTIONS
from robustseg.corruptions.common import COMMON

_NOISE = (0.08, 0.12, 0.18, 0.26, 0.38)
_BRIGHT = (0.1, 0.2, 0.3, 0.4, 0.5)
_CONTRAST = (0.4, 0.3, 0.2, 0.1, 0.05)
_DEFOCUS = ((3, 0.1), (4, 0.5), (6, 0.5), (8, 0.5), (10, 0.5))
_MOTION = (10, 15, 15, 15, 20)
_JPEG = (25.0, 18.0, 15.0, 10.0, 7.0)


def _gaussian_noise(x: torch.Tensor, s: int) -> torch.Tensor:
    return x + _NOISE[s - 1] * torch.randn_like(x)


def _brightness(x: torch.Tensor, s: int) -> torch.Tensor:
    import kornia.color

    hsv = kornia.color.rgb_to_hsv(x)
    hsv[:, 2] = (hsv[:, 2] + _BRIGHT[s - 1]).clamp(0, 1)
    return kornia.color.hsv_to_rgb(hsv)


def _contrast(x: torch.Tensor, s: int) -> torch.Tensor:
    mean = x.mean(dim=(2, 3), keepdim=True)
    return (x - mean) * _CONTRAST[s - 1] + mean


def _defocus(x: torch.Tensor, s: int) -> torch.Tensor:
    import kornia.filters
    from imagecorruptions.corruptions import disk

    kernel = torch.from_numpy(disk(*_DEFOCUS[s - 1])).to(x)
    return kornia.filters.filter2d(x, kernel[None], border_type="reflect")


def _motion(x: torch.Tensor, s: int) -> torch.Tensor:
    import kornia.filters

    angle = torch.empty(x.shape[0], device=x.device).uniform_(-45, 45)
    return kornia.filters.motion_blur(x, 2 * _MOTION[s - 1] + 1, angle, torch.zeros_like(angle))


def _jpeg(x: torch.Tensor, s: int) -> torch.Tensor:
    import kornia.enhance

    quality = torch.full((x.shape[0],), _JPEG[s - 1], device=x.device)
    return kornia.enhance.jpeg_codec_differentiable(x, quality)


EQUIVALENTS: dict[str, Callable[[torch.Tensor, int], torch.Tensor]] = {
    "gaussian_noise": _gaussian_noise,
    "brightness": _brightness,
    "contrast": _contrast,
    "defocus_blur": _defocus,
    "motion_blur": _motion,
    "jpeg_compression": _jpeg,
}


def _timed(fn: Callable[[], torch.Tensor], device: torch.device, repeats: int) -> tuple[float, Any]:
    out = fn()  # warm-up (imports, kernels)
    best = math.inf
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - start)
    return best, out


def _agreement(
    name: str, clean: torch.Tensor, ref: torch.Tensor, ours: torch.Tensor
) -> dict[str, float]:
    ours = (ours.clamp(0, 1) * 255).floor() / 255  # the reference truncates to uint8 too
    if name == "gaussian_noise":
        damage = float((ref - clean).abs().mean()), float((ours - clean).abs().mean())
        return {"damage_reference": damage[0], "damage_equivalent": damage[1]}
    mae = float((ref - ours).abs().mean())
    mse = float(((ref - ours) ** 2).mean())
    return {"mean_abs_diff": mae, "psnr_db": 10 * math.log10(1 / mse) if mse else math.inf}


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    """One row per (corruption, severity, implementation)."""
    device = torch.device(args.device)
    data = DATASETS.create(
        "synthetic-indoor", split="test", image_size=args.size, num_items=args.images, seed=0
    )
    images = torch.stack([data[i][0] for i in range(args.images)]).to(device)
    rows: list[dict[str, Any]] = []
    for name in args.corruptions or CORRUPTIONS.list():
        corrupt = CORRUPTIONS.create(name)
        batch = images[: args.glass_images] if name == "glass_blur" else images
        ids = list(range(batch.shape[0]))
        for s in args.severities:
            call = functools.partial(corrupt, batch, s, seed=0, sample_ids=ids)
            seconds, ref = _timed(call, device, args.repeats)
            impl = "imagecorruptions" if name in COMMON else "kornia/torch"
            row = {"corruption": name, "severity": s, "implementation": impl,
                   "images": batch.shape[0], "images_per_s": batch.shape[0] / seconds}  # fmt: skip
            rows.append(row)
            print(json.dumps(row), flush=True)
            if name in EQUIVALENTS:
                fn = EQUIVALENTS[name]
                seconds, ours = _timed(functools.partial(fn, batch, s), device, args.repeats)
                rows.append({**row, "implementation": "kornia/torch equivalent",
                             "images_per_s": batch.shape[0] / seconds,
                             **_agreement(name, batch, ref, ours)})  # fmt: skip
                print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=64)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--glass-images", type=int, default=4)
    parser.add_argument("--severities", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--corruptions", nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="write the rows to this file")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = run(args)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump(rows, handle, indent=1)


if __name__ == "__main__":
    main()
