"""The torchattacks adapter: ``ta:<ClassName>`` entries of ``ATTACKS``.

`torchattacks <https://github.com/Harry24k/adversarial-attacks-pytorch>`_ (Kim 2020) is
written for classification; the classes listed in :data:`SUPPORTED` also run on dense
logits ``[B, C, H, W]`` with labels ``[B, H, W]`` (checked by robustseg's tests on
torchattacks 3.5.1), because their loss is a ``CrossEntropyLoss`` (or a KL / MSE) that
accepts the extra spatial dimensions. The adapter

- imports torchattacks only when an entry is created (``MissingDependencyError`` with the
  install hint when it is absent);
- passes keyword arguments through to the class (checked against its signature) and
  robustseg's ``eps`` as its ``eps`` (``max_epsilon`` for PIFGSM / PIFGSMPP, where
  ``steps`` maps to ``num_iter_set``);
- maps ignored pixels (``ignore_index``) to -100, the ignore value of torchattacks'
  ``CrossEntropyLoss``;
- wraps the model so torchattacks' ``model.eval()`` / ``model.train()`` calls are no-ops:
  the model keeps the mode it was given, like every robustseg attack;
- draws torchattacks' random numbers from the global torch generator forked and seeded
  with ``seed`` (the caller's RNG state is untouched). torchattacks draws for the whole
  batch at once, so with ``sample_ids`` the randomised classes (:data:`STOCHASTIC`) run
  image by image, each seeded with ``derive_seed(seed, sample_id)``: correct, but
  without batching;
- runs targeted attacks with ``set_mode_targeted_by_label`` on the target mask;
- runs float64 images in float32 (torchattacks makes float32 tensors of its own) and
  projects the result onto the eps ball around the float64 images.

Classes that do not work on dense logits are not registered; :data:`UNSUPPORTED` says
why, and ``TorchAttack("APGD")`` raises a :class:`ConfigError` with that reason.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import io
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

import torch
from torch import Tensor, nn

from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.steps import project_
from robustseg.errors import ConfigError, MissingDependencyError
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource, derive_seed
from robustseg.validation import check_int, check_positive_float

__all__ = [
    "PREFIX",
    "SINGLE_STEP",
    "STOCHASTIC",
    "SUPPORTED",
    "TA_DEFAULT_STEPS",
    "UNSUPPORTED",
    "TorchAttack",
    "check_entry_name",
    "import_torchattacks",
]

INSTALL_HINT = "pip install --no-deps torchattacks scipy tqdm"
#: The prefix of the adapter's ATTACKS entries.
PREFIX = "ta:"
TA_IGNORE_INDEX = -100

#: torchattacks classes that run on dense logits, with their norm and description.
SUPPORTED: dict[str, tuple[str, str]] = {
    "FGSM": ("linf", "FGSM (Goodfellow et al. 2015)"),
    "BIM": ("linf", "BIM / I-FGSM (Kurakin et al. 2017)"),
    "RFGSM": ("linf", "R+FGSM (Tramer et al. 2018)"),
    "PGD": ("linf", "PGD (Madry et al. 2018)"),
    "PGDL2": ("l2", "PGD in L2 (Madry et al. 2018)"),
    "EOTPGD": ("linf", "EOT-PGD (Athalye et al. 2018; Liu et al. 2019)"),
    "FFGSM": ("linf", "Fast FGSM with random init (Wong et al. 2020)"),
    "TPGD": ("linf", "TRADES' KL-PGD (Zhang et al. 2019)"),
    "MIFGSM": ("linf", "momentum I-FGSM (Dong et al. 2018)"),
    "UPGD": ("linf", "universal PGD variant of torchattacks"),
    "NIFGSM": ("linf", "Nesterov I-FGSM (Lin et al. 2020)"),
    "SINIFGSM": ("linf", "scale-invariant Nesterov I-FGSM (Lin et al. 2020)"),
    "VMIFGSM": ("linf", "variance-tuned MI-FGSM (Wang & He 2021)"),
    "VNIFGSM": ("linf", "variance-tuned NI-FGSM (Wang & He 2021)"),
    "PIFGSM": ("linf", "patch-wise I-FGSM (Gao et al. 2020)"),
    "PIFGSMPP": ("linf", "patch-wise++ I-FGSM (Gao et al. 2021)"),
}

#: Supported classes that take one step (no ``steps`` argument).
SINGLE_STEP = frozenset({"FGSM", "FFGSM"})
#: torchattacks' default ``steps`` (``num_iter_set`` for PIFGSM / PIFGSMPP) of the others.
TA_DEFAULT_STEPS = 10

#: Supported classes that draw random numbers (run per image when ``sample_ids`` is given).
STOCHASTIC = frozenset(
    {"RFGSM", "PGD", "PGDL2", "EOTPGD", "FFGSM", "TPGD", "UPGD", "VMIFGSM", "VNIFGSM"}
)

_PER_SAMPLE = "it indexes per-sample labels of shape [B] (classification only)"
#: torchattacks classes that do not work on dense logits, with the reason.
UNSUPPORTED: dict[str, str] = {
    "VANILA": "it does not perturb the input",
    "GN": "Gaussian noise is not bounded by an eps ball",
    "APGD": _PER_SAMPLE,
    "APGDT": _PER_SAMPLE,
    "FAB": _PER_SAMPLE,
    "Square": _PER_SAMPLE,
    "CW": _PER_SAMPLE,
    "DeepFool": _PER_SAMPLE,
    "SparseFool": _PER_SAMPLE,
    "JSMA": _PER_SAMPLE,
    "OnePixel": _PER_SAMPLE,
    "Pixle": _PER_SAMPLE,
    "EADL1": _PER_SAMPLE,
    "EADEN": _PER_SAMPLE,
    "SPSA": _PER_SAMPLE,
    "DIFGSM": "its input diversity resizes to a square, misaligning logits and labels",
    "TIFGSM": "its input diversity resizes to a square, misaligning logits and labels",
    "Jitter": "it one-hot encodes labels channel-last, which fails on dense logits",
    "PGDRS": "its noise expansion mismatches dense labels",
    "PGDRSL2": "its noise expansion mismatches dense labels",
    "AutoAttack": "it is an ensemble of classification attacks (APGD, FAB, Square)",
    "MultiAttack": "it is a wrapper; combine robustseg attacks instead",
    "LGV": "it is a wrapper that fine-tunes surrogate models",
}

# robustseg argument -> torchattacks argument, where the class spells it differently.
_RENAMES: dict[str, dict[str, str]] = {
    "PIFGSM": {"eps": "max_epsilon", "steps": "num_iter_set"},
    "PIFGSMPP": {"eps": "max_epsilon", "steps": "num_iter_set"},
}


def import_torchattacks() -> ModuleType:
    """Import torchattacks.

    Raises:
        MissingDependencyError: it is not installed (with the install command as hint).
    """
    try:
        return importlib.import_module("torchattacks")
    except ImportError as exc:
        raise MissingDependencyError(
            f"The torchattacks adapter needs the package torchattacks ({exc})",
            hint=INSTALL_HINT,
        ) from None


class _ModeLockedModel(nn.Module):
    """The model as torchattacks sees it: plain logits, and ``train()`` / ``eval()`` are
    no-ops so the wrapped model keeps its mode."""

    def __init__(self, model: nn.Module, forward: CheckedForward) -> None:
        super().__init__()
        self.model = model
        self._forward = forward
        self.training = model.training

    def train(self, mode: bool = True) -> _ModeLockedModel:
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._forward(x)


@contextlib.contextmanager
def _seeded(seed: int, device: torch.device) -> Iterator[None]:
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def _check_class(attack_class: str) -> None:
    """Raise a :class:`ConfigError` for a torchattacks class the adapter does not run."""
    supported = f"supported: {', '.join('ta:' + n for n in SUPPORTED)}"
    if attack_class in UNSUPPORTED:
        raise ConfigError(
            f"torchattacks.{attack_class} does not work on dense segmentation logits: "
            f"{UNSUPPORTED[attack_class]}",
            hint=supported,
        )
    if attack_class not in SUPPORTED:
        raise ConfigError(f"Unknown torchattacks class '{attack_class}'", hint=supported)


# The arguments of Attack the adapter takes itself; every other one goes to torchattacks.
_COMMON = tuple(name for name in inspect.signature(Attack).parameters if name != "norm")


class TorchAttack(Attack):
    """A torchattacks attack run on dense logits (see the module docstring).

    Its norm is the class's (L-inf, or L2 for ``PGDL2``); its other parameters and
    defaults are torchattacks' (Kim, "Torchattacks: A PyTorch Repository for Adversarial
    Attacks", arXiv:2010.01950), except ``eps``, which defaults to robustseg's 0.01.

    Args:
        attack_class: the torchattacks class name, one of :data:`SUPPORTED`.
        **kwargs: the arguments of :class:`~robustseg.attacks.Attack` except ``norm``
            (``eps`` is passed as the class's ``eps``, ``ignore_index`` is mapped to
            -100, ``seed`` seeds torchattacks' random numbers, ``targeted`` / ``target``
            run the ``targeted_by_label`` mode), and the class's own (``alpha``,
            ``steps``, ``random_start``, ``decay`` ...), passed to it.

    Raises:
        ConfigError: an unsupported class (with the reason), an argument the class does
            not take, ``steps < 1`` or ``alpha <= 0``, or targeted mode for a class
            without it.
        MissingDependencyError: torchattacks is not installed.
    """

    def __init__(self, attack_class: str, **kwargs: Any) -> None:
        _check_class(attack_class)
        common = {key: kwargs.pop(key) for key in _COMMON if key in kwargs}
        super().__init__(norm=SUPPORTED[attack_class][0], **common)
        self.attack_class = attack_class
        self.name = f"{PREFIX}{attack_class}"
        if "steps" in kwargs:
            check_int("steps", kwargs["steps"], minimum=1)
        if "alpha" in kwargs:
            check_positive_float("alpha", kwargs["alpha"])
        self.kwargs = dict(kwargs)
        self._class: type[Any] = getattr(import_torchattacks(), attack_class)
        renames = _RENAMES.get(attack_class, {})
        self._ta_kwargs = {renames.get(k, k): v for k, v in {"eps": self.eps, **kwargs}.items()}
        accepted = [p for p in inspect.signature(self._class.__init__).parameters][2:]
        for key in self._ta_kwargs:
            if key not in accepted:
                raise ConfigError(
                    f"Unknown argument `{key}` for attack '{self.name}'",
                    hint=f"torchattacks.{attack_class} accepts: {', '.join(accepted)}",
                )

    def _parameters(self) -> dict[str, Any]:
        return {"attack_class": self.attack_class, "kwargs": dict(sorted(self.kwargs.items()))}

    def _build(self, forward: CheckedForward, device: torch.device) -> Any:
        wrapped = _ModeLockedModel(forward.model, forward)
        with contextlib.redirect_stdout(io.StringIO()):  # torchattacks prints on odd models
            attack = self._class(wrapped, **self._ta_kwargs)
        attack.set_device(device)
        if self.targeted:
            if "targeted" not in getattr(attack, "supported_mode", ()):
                raise ConfigError(
                    f"torchattacks.{self.attack_class} has no targeted mode",
                    hint="use a native robustseg attack (pgd, segpgd, ...) for targeted runs",
                )
            attack.set_mode_targeted_by_label(quiet=True)
        return attack

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        if images.dtype == torch.float32:
            return self._run(forward, images, labels, rng)
        # torchattacks builds float32 tensors of its own (PIFGSM's kernel, ...): run it in
        # float32 and project the result onto the ball around the images in their dtype.
        adv = self._run(forward, images.float(), labels, rng).to(images.dtype)
        project_(adv, images, self.eps, self.norm)
        return adv

    def _run(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        attack = self._build(forward, images.device)
        ta_labels = labels.masked_fill(labels == self.ignore_index, TA_IGNORE_INDEX)
        run: Callable[[Tensor, Tensor], Tensor] = attack
        if rng.sample_ids is None or self.attack_class not in STOCHASTIC:
            with _seeded(self.seed, images.device):
                return run(images, ta_labels).detach()
        out = torch.empty_like(images)
        for i, sample_id in enumerate(rng.sample_ids):
            with _seeded(derive_seed(self.seed, sample_id), images.device):
                out[i : i + 1] = run(images[i : i + 1], ta_labels[i : i + 1]).detach()
        return out


def check_entry_name(name: str) -> None:
    """Raise the reason when ``name`` is ``ta:<Class>`` of a class the adapter refuses.

    Raises:
        ConfigError: a torchattacks class that does not work on dense logits (why not).
    """
    if name.startswith(PREFIX) and name[len(PREFIX) :] in UNSUPPORTED:
        _check_class(name[len(PREFIX) :])


def _factory(class_name: str) -> Callable[..., TorchAttack]:
    norm, what = SUPPORTED[class_name]

    def create(**kwargs: Any) -> TorchAttack:
        return TorchAttack(class_name, **kwargs)

    # What the bench reads (the attributes of Attack): torchattacks' iterations.
    single_step = class_name in SINGLE_STEP
    create.iteration_argument = None if single_step else "steps"  # type: ignore[attr-defined]
    create.default_iterations = 1 if single_step else TA_DEFAULT_STEPS  # type: ignore[attr-defined]
    create.requires = "torchattacks"  # type: ignore[attr-defined]
    create.__name__ = create.__qualname__ = f"ta_{class_name}"
    create.__doc__ = (
        f"torchattacks.{class_name} on dense logits: {what}, {norm} (see TorchAttack).\n\n"
        "Keyword arguments are TorchAttack's and torchattacks': eps, ignore_index, seed,\n"
        "targeted, target, free_class, and the class's own (alpha, steps, ...)."
    )
    return create


for _name, (_norm, _what) in SUPPORTED.items():
    ATTACKS.register(
        f"{PREFIX}{_name}",
        description=f"torchattacks.{_name}: {_what}, {_norm}.",
        obj=_factory(_name),
    )
