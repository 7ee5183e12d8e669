"""A fitted attack's files: its learnt state (safetensors) and the JSON sidecar beside it.

:meth:`FittedAttack.save <robustseg.attacks.fitted.FittedAttack.save>` writes two files::

    NAME.safetensors   the learnt state (every tensor of FittedAttack.state)
    NAME.json          its sidecar: describe(), the fit (fit_info), fit_digest() (the
                       digest of the state, :func:`state_digest`) and its own digest

:meth:`FittedAttack.load <robustseg.attacks.fitted.FittedAttack.load>` reads them into an
attack described the same way; :func:`load_fitted` rebuilds the attack from the sidecar.
Both check the digests (:func:`state_verdict`): a sidecar that does not match its own
digest, or a state that does not match the sidecar's ``fit_digest``, is refused (damaged or
edited); a sidecar written before sidecars recorded their own digest is read as before.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robustseg._atomic import atomic_write, atomic_write_json
from robustseg._digest import Verdict, record_verdict, sign
from robustseg.errors import ConfigError

if TYPE_CHECKING:
    import torch

    from robustseg.attacks.fitted import FittedAttack

__all__ = [
    "SIDECAR_FORMAT",
    "load_fitted",
    "load_state",
    "read_sidecar",
    "save_state",
    "sidecar_path",
    "state_digest",
    "state_verdict",
]

#: The version of the sidecar's layout.
SIDECAR_FORMAT = 1


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The JSON sidecar of a saved fitted state: ``path`` with the suffix ``.json``.

    Example:
        >>> sidecar_path("runs/universal.safetensors").as_posix()
        'runs/universal.json'
    """
    return Path(path).with_suffix(".json")


def state_digest(state: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 of a learnt state: every entry's name, dtype, shape and bytes, in name order."""
    import torch

    digest = hashlib.sha256()
    for key in sorted(state):
        tensor = state[key].detach().cpu().contiguous()
        digest.update(f"{key}:{tensor.dtype}:{list(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_state(attack: FittedAttack, path: str | os.PathLike[str]) -> Path:
    """Write the learnt state of ``attack`` to ``path`` (safetensors) and its sidecar.

    Returns:
        ``path``.

    Raises:
        ConfigError: not fitted, or ``path`` ends in ``.json`` (the sidecar's name).
        RobustSegError: the files cannot be written.
    """
    from safetensors.torch import save_file

    state = attack.require_state(f"save to {path}")
    target = Path(path)
    if target.suffix == ".json":
        raise ConfigError(
            f"Expected `path` not to end in .json (the sidecar's suffix), but got {target}",
            hint="save to e.g. universal.safetensors",
        )
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    atomic_write(target, lambda tmp: save_file(tensors, str(tmp)))
    sidecar = {
        "format": SIDECAR_FORMAT,
        "attack": attack.describe(),
        "fit": attack.fit_info,
        "fit_digest": attack.fit_digest(),
    }
    atomic_write_json(sidecar_path(target), sign(sidecar))
    return target


def load_state(attack: FittedAttack, path: str | os.PathLike[str]) -> None:
    """Read a state written by :func:`save_state` into ``attack`` (described the same way).

    Raises:
        ConfigError: a missing or unreadable file, a sidecar that does not match its own
            digest (damaged or edited), a sidecar whose description differs from the
            attack's (naming the parameters), or tensors whose digest is not the sidecar's.
    """
    sidecar = _checked_sidecar(path)
    mine, theirs = attack.describe(), sidecar.get("attack", {})
    differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    if differ:
        shown = ", ".join(f"{k}={theirs.get(k)!r} (here {mine.get(k)!r})" for k in differ)
        raise ConfigError(
            f"The fitted state in {path} was learnt by another attack: {shown}",
            hint="create the attack with the parameters in the sidecar, or use load_fitted",
        )
    _load_tensors(attack, path, sidecar)


def _read_tensors(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except (OSError, SafetensorError) as exc:
        raise ConfigError(f"Cannot read the fitted state {path}: {exc}") from exc


def _load_tensors(
    attack: FittedAttack, path: str | os.PathLike[str], sidecar: dict[str, Any]
) -> None:
    from robustseg.attacks.fitted import PERTURBATION

    tensors = _read_tensors(path)
    if PERTURBATION not in tensors or state_digest(tensors) != sidecar.get("fit_digest"):
        raise ConfigError(
            f"The fitted state {path} does not match the digest its sidecar "
            f"{sidecar_path(path)} records (fit_digest differs: the files were damaged or "
            "edited, or come from different saves)",
            hint="restore both files from a copy, or fit and save the attack again",
        )
    attack.state = tensors
    attack.fit_info = sidecar.get("fit")


def state_verdict(path: str | os.PathLike[str]) -> tuple[Path, Verdict]:
    """Whether the fitted state saved at ``path`` and its sidecar are the files
    :func:`save_state` wrote: the sidecar matches its own digest and the state matches the
    sidecar's ``fit_digest``.

    Returns:
        The first of the two files that is not intact and its verdict (the sidecar's is
        ``UNRECORDED`` when it records no digest of its own), or ``(path, Verdict.INTACT)``.

    Raises:
        ConfigError: a missing or unreadable file, naming it.
    """
    sidecar = read_sidecar(path)
    verdict = record_verdict(sidecar)
    if verdict is not Verdict.INTACT:
        return sidecar_path(path), verdict
    intact = state_digest(_read_tensors(path)) == sidecar.get("fit_digest")
    return Path(path), Verdict.INTACT if intact else Verdict.MISMATCH


def _checked_sidecar(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The sidecar of ``path``, refused when it does not match its own digest."""
    sidecar = read_sidecar(path)
    if record_verdict(sidecar) is Verdict.MISMATCH:
        raise ConfigError(
            f"The sidecar {sidecar_path(path)} of the fitted state {path} "
            f"{Verdict.MISMATCH.describe()}",
            hint="restore both files from a copy, or fit and save the attack again",
        )
    return sidecar


def read_sidecar(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON sidecar of the fitted state saved at ``path``.

    Raises:
        ConfigError: missing, unreadable or not a sidecar, naming the file.
    """
    sidecar = sidecar_path(path)
    try:
        content = json.loads(sidecar.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"Cannot read the sidecar {sidecar} of the fitted state {path}: {exc}",
            hint="a fitted state is saved as two files: NAME.safetensors and NAME.json",
        ) from exc
    if not isinstance(content, dict) or content.get("format") != SIDECAR_FORMAT:
        raise ConfigError(
            f"Expected {sidecar} to be a fitted-attack sidecar of format {SIDECAR_FORMAT}, "
            f"but got {str(content)[:80]}"
        )
    return content


def load_fitted(path: str | os.PathLike[str]) -> FittedAttack:
    """The fitted attack saved at ``path``: created from its sidecar, its state loaded.

    Raises:
        ConfigError: as :meth:`FittedAttack.load`; the saved attack is not a fitted one or
            was targeted at a mask (which the sidecar describes but does not hold).
    """
    from robustseg.attacks.fitted import FittedAttack
    from robustseg.registry import ATTACKS

    described = dict(_checked_sidecar(path).get("attack", {}))
    name = described.pop("name", None)
    if isinstance(described.get("target"), dict):
        raise ConfigError(
            f"Cannot rebuild the attack of {path}: it was targeted at a mask",
            hint="create the attack with its mask and call attack.load(path)",
        )
    attack = ATTACKS.create(str(name), **described)
    if not isinstance(attack, FittedAttack):
        raise ConfigError(f"Expected {path} to hold a fitted attack, but '{name}' is not one")
    return attack.load(path)
