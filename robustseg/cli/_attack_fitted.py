"""``robustseg attack`` with a fitted attack (``patch``, ``universal``): fit it, or load it.

A fitted attack learns one perturbation on training images before it is applied to the
attacked split. :func:`ready_fitted` fits it on the first ``fit_images`` items of the fit
split (in order, batches of ``batch_size``, ``steps`` optimisation steps), or loads a state
saved earlier (``--fitted FILE``), and writes what was learnt under ``OUT/fitted/``::

    fitted/<name>.safetensors   the learnt state (load it again with --fitted)
    fitted/<name>.json          its sidecar: the attack's description, how it was fitted
    fitted/patch.png            a patch as printed (its own resolution), or
    fitted/universal.png        the universal perturbation, amplified to be visible
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from robustseg._atomic import make_dirs
from robustseg.attacks.fitted import FittedAttack
from robustseg.attacks.fitted_files import load_fitted
from robustseg.errors import ConfigError

__all__ = ["FITTED_DIR", "applied_summary", "load_saved", "ready_fitted"]

#: The folder under ``--out`` that holds the fitted state and its image.
FITTED_DIR = "fitted"


def load_saved(path: Path, attack: str) -> FittedAttack:
    """The fitted attack saved at ``path`` (``--fitted``); it must be the ``--attack`` one.

    Raises:
        ConfigError: unreadable files (naming them), or a state of another attack.
    """
    loaded = load_fitted(path)
    if loaded.name != attack:
        raise ConfigError(
            f"Expected --fitted {path} to hold a '{attack}' state (--attack), but it holds "
            f"'{loaded.name}'",
            hint=f"pass --attack {loaded.name}",
        )
    return loaded


def ready_fitted(
    adversary: FittedAttack,
    model: nn.Module,
    fit_data: Any,
    *,
    fit_images: int,
    batch_size: int,
    device: torch.device,
    out: Path,
) -> dict[str, Any]:
    """Fit ``adversary`` on ``fit_data`` (unless it is already fitted) and save it under
    ``out/fitted``.

    Args:
        adversary: the fitted attack (fitted already when it was loaded).
        model: the model attacked, moved to ``device`` for the fit.
        fit_data: the split it is fitted on (a SegDataset).
        fit_images: how many of its first items.
        batch_size: images per fit step (the attack's ``steps`` steps).
        device: where the fit runs.
        out: the ``--out`` folder.

    Returns:
        What to record in summary.json: the fit (or the loaded file) and the files written.
    """
    info: dict[str, Any] = {}
    if not adversary.is_fitted:
        adversary.fit_on(model.to(device), fit_data, batch_size=batch_size, limit=fit_images)
        count = min(fit_images, len(fit_data))
        info["fitted_on"] = {"split": getattr(fit_data, "split", None), "images": count}
    folder = make_dirs(Path(out) / FITTED_DIR)
    state = adversary.save(folder / f"{adversary.name}.safetensors")
    info["state"] = state.as_posix()
    info["fit"] = adversary.fit_info
    picture = _save_picture(adversary, folder)
    if picture is not None:
        info["image"] = picture.as_posix()
    return info


def _save_picture(adversary: FittedAttack, folder: Path) -> Path | None:
    """The patch PNG or the amplified universal perturbation, when the attack draws one."""
    for method, file in (("save_patch", "patch.png"), ("save_image", "universal.png")):
        if hasattr(adversary, method):
            return Path(getattr(adversary, method)(folder / file))
    return None


def applied_summary(adversary: FittedAttack) -> dict[str, Any]:
    """After the attack ran: what a patch came to (mean coverage, images skipped)."""
    summary: dict[str, Any] = {}
    for key in ("mean_coverage", "skipped"):
        if hasattr(adversary, key):
            summary[key] = getattr(adversary, key)
    return summary
