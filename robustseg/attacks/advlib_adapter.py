"""The adv-lib adapter: ``advlib:<attack>`` entries of ``ATTACKS``.

`adv-lib <https://github.com/jeromerony/adversarial-library>`_ (Rony, BSD) ships
minimal-norm attacks for semantic segmentation in ``adv_lib.attacks.segmentation``:
ALMA prox (Rony et al., "Proximal Splitting Adversarial Attack for Semantic
Segmentation", CVPR 2023), ASMA (Ozbulak et al. 2019), DAG (Xie et al. 2017), PDGD and
PDPGD (Matyasko & Chau 2021). A minimal-norm attack looks for the *smallest*
perturbation that fools ``adv_threshold`` (99 %) of the pixels; robustseg measures
robustness inside a fixed ``eps`` ball. The adapter

- imports adv-lib only when an entry is created (``MissingDependencyError`` with the
  install hint when it is absent; ``import robustseg`` and listing ``ATTACKS`` never
  need it);
- projects the attack's result onto the ``eps`` ball of the entry's norm and clips it to
  [0, 1], so it joins the matrix and the worst case like any robustseg attack (the
  projection of a minimal-norm point is a heuristic eps-bounded attack, not a bound);
- refuses models with fewer classes than the entry (in its norm) supports
  (:data:`ENTRIES`), checked at the first forward of a call: ALMA prox's DLR loss takes
  the top 3 logits (4 when targeted); in L2, PDGD, PDPGD and DAG were measured to fool
  little or nothing on 2 classes, far less than L2 ``pgd`` (``benchmarks/advlib_classes.py``);
- passes ignored pixels (``ignore_index``) to adv-lib as its ``masks`` and relabels them
  ``num_classes`` (adv-lib's own convention for void pixels);
- maps robustseg's ``steps`` to the function's ``num_steps`` / ``max_iter`` and its
  ``norm`` to ``pdpgd``'s ``norm`` and ``dag``'s ``p``; every other keyword goes to the
  function (checked against its signature; Greek names may be spelled in ASCII:
  ``gamma`` for ``γ``, ``scale_gamma`` for ``scale_γ``, ``mu_init`` for ``μ_init``);
- runs the functions eagerly: ``alma_prox`` decorates its proximal operator with
  ``torch.compile``, whose first call costs minutes on a CPU; ``compile=True`` lets it
  compile (this also lets a compiled model compile during the attack);
- seeds adv-lib's random numbers (``random_init`` of ``pdgd`` / ``pdpgd``, drawn from
  the global generator) from ``seed`` inside a forked generator (the caller's RNG state
  is untouched). With ``sample_ids``, entries whose steps couple the images of a batch
  (ASMA's step size uses the batch IoU; ALMA prox's proximal search runs to the batch's
  largest perturbation) and randomised runs attack image by image, each seeded with
  ``derive_seed(seed, sample_id)``: correct, but without batching.

ASMA ascends the logits of its labels at the pixels not yet predicted as them: it is a
targeted attack (untargeted, it would push predictions towards the ground truth), so
``advlib:asma`` always runs targeted, with the target ``"obstacle-to-free"`` unless one
is given.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import inspect
from collections.abc import Callable, Iterator
from typing import Any, Optional

import torch
from torch import Tensor

from robustseg.attacks.base import Attack
from robustseg.attacks.forward import CheckedForward
from robustseg.attacks.steps import project_
from robustseg.errors import ConfigError, MissingDependencyError
from robustseg.registry import ATTACKS
from robustseg.seeding import RandomSource, derive_seed
from robustseg.validation import check_bool, check_float, check_int, check_norm

__all__ = [
    "ENTRIES",
    "INSTALL_HINT",
    "STRONG_MIN_CLASSES",
    "AdvLibAttack",
    "AdvLibEntry",
    "import_advlib",
    "strong_min_classes",
]

INSTALL_HINT = (
    "pip install 'robustseg[advlib]' (its dependency visdom builds only with "
    "setuptools<81: PIP_CONSTRAINT=<a file holding setuptools<81>; see docs/install.md)"
)
#: The target ASMA runs with when none is given.
ASMA_DEFAULT_TARGET = "obstacle-to-free"


_TWO = "a one-class model has nothing to misclassify"
# Why the L2 runs are refused on 2 classes (measured by benchmarks/advlib_classes.py).
_L2_TWO = (
    "in L2 it was measured to fool little or nothing on 2 classes, far less than L2 pgd: "
    "its minimal-norm point flips 99 % of the pixels (on 2 classes, every pixel to the "
    "other class), far outside the eps ball, and shrunk onto the ball it keeps too little "
    "of the attack"
)


@dataclasses.dataclass(frozen=True)
class AdvLibEntry:
    """What robustseg knows about one function of ``adv_lib.attacks.segmentation``.

    Args:
        function: the function's name in ``adv_lib.attacks.segmentation``.
        norms: the norms the entry runs in (the first is its default).
        description: one line for ``ATTACKS`` listings.
        min_classes: the fewest classes an untargeted run supports.
        min_classes_targeted: the fewest classes a targeted run supports.
        norm_min_classes: per norm, the fewest classes a run in that norm supports (both
            modes), where it is more than the above.
        classes_reason: why fewer classes are refused.
        steps_argument: the function's name for robustseg's ``steps``.
        couples_batch: whether its steps depend on the other images of the batch.
        targeted_only: whether the attack only makes sense targeted.
    """

    function: str
    norms: tuple[str, ...]
    description: str
    min_classes: int = 2
    min_classes_targeted: int = 2
    norm_min_classes: tuple[tuple[str, int], ...] = ()
    classes_reason: str = _TWO
    steps_argument: str = "num_steps"
    couples_batch: bool = False
    targeted_only: bool = False

    def needed_classes(self, norm: str, targeted: bool) -> int:
        """The fewest classes a run in ``norm`` (targeted or not) supports."""
        least = self.min_classes_targeted if targeted else self.min_classes
        return max(least, dict(self.norm_min_classes).get(norm, least))

    def classes_text(self) -> str:
        """The class counts it supports, for listings (``>= 2 (L2: >= 3)``)."""
        text = f">= {self.min_classes}"
        if self.min_classes_targeted != self.min_classes:
            text += f" (targeted: >= {self.min_classes_targeted})"
        for norm, least in self.norm_min_classes:
            text += f" ({norm}: >= {least})"
        return text


#: The fewest test classes on which ``strong`` adds adv-lib entries: on 2 classes ALMA
#: prox cannot run, and DAG and PDPGD (L-inf) were measured to lower the mIoU less than
#: ``pgd`` (docs/concepts.md).
STRONG_MIN_CLASSES = 3

#: The registered entries by name.
ENTRIES: dict[str, AdvLibEntry] = {
    "advlib:alma_prox": AdvLibEntry(
        "alma_prox",
        ("linf",),
        "ALMA prox (Rony et al. 2023), minimal L-inf norm",
        min_classes=3,
        min_classes_targeted=4,
        classes_reason="its DLR loss takes the top 3 logits (top 4 when targeted)",
        couples_batch=True,
    ),
    "advlib:asma": AdvLibEntry(
        "asma",
        ("l2",),
        "ASMA (Ozbulak et al. 2019), targeted, minimal L2 norm",
        couples_batch=True,
        targeted_only=True,
    ),
    "advlib:dag": AdvLibEntry(
        "dag",
        ("linf", "l2"),
        "DAG (Xie et al. 2017), L-inf or L2 steps",
        norm_min_classes=(("l2", 3),),
        classes_reason=_L2_TWO,
        steps_argument="max_iter",
    ),
    "advlib:pdgd": AdvLibEntry(
        "pdgd",
        ("l2",),
        "primal-dual gradient descent (Matyasko & Chau 2021), minimal L2 norm",
        min_classes=3,
        min_classes_targeted=3,
        classes_reason=_L2_TWO,
    ),
    "advlib:pdpgd": AdvLibEntry(
        "pdpgd",
        ("linf", "l2"),
        "primal-dual proximal gradient descent (Matyasko & Chau 2021), L-inf or L2",
        norm_min_classes=(("l2", 3),),
        classes_reason=_L2_TWO,
    ),
}

# Arguments the adapter sets itself; never passed through.
_OWN = ("model", "inputs", "labels", "masks", "targeted", "callback", "norm", "p")
# ASCII spellings of the Greek letters in adv-lib's argument names.
_GREEK = {"alpha": "α", "beta": "β", "gamma": "γ", "tau": "τ", "mu": "μ", "rho": "ρ"}
_GREEK["epsilon"] = "ε"
# The arguments of Attack the adapter takes itself.
_COMMON = tuple(inspect.signature(Attack).parameters)


def import_advlib() -> Any:
    """Import ``adv_lib.attacks.segmentation``.

    Raises:
        MissingDependencyError: adv-lib is not installed (with the install hint).
    """
    try:
        return importlib.import_module("adv_lib.attacks.segmentation")
    except ImportError as exc:
        raise MissingDependencyError(
            f"The adv-lib adapter needs the package adv-lib ({exc})", hint=INSTALL_HINT
        ) from None


def _advlib_name(key: str) -> str:
    """adv-lib's spelling of ``key`` (``scale_gamma`` -> ``scale_γ``)."""
    return "_".join(_GREEK.get(part, part) for part in key.split("_"))


def _check_value(key: str, value: Any, parameter: inspect.Parameter) -> Any:
    """``value`` checked against adv-lib's annotation (or default) of the parameter."""
    kind = parameter.annotation
    if kind is inspect.Parameter.empty:
        kind = type(parameter.default)
    if kind is bool:
        return check_bool(key, value)
    if kind is int:
        return check_int(key, value)
    if kind is float or kind == Optional[float]:  # noqa: UP045 - adv-lib's annotation
        return check_float(key, value)
    return value


@contextlib.contextmanager
def _seeded(seed: int, device: torch.device) -> Iterator[None]:
    """The global generators forked and seeded with ``seed`` (restored on exit)."""
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        yield


def _eager() -> contextlib.AbstractContextManager[Any]:
    """``torch.compile``'d functions run eagerly inside this context."""
    set_stance = getattr(torch.compiler, "set_stance", None)
    if set_stance is not None:  # torch >= 2.6
        return set_stance("force_eager")
    return torch._dynamo.config.patch(disable=True)


class _LastIterate:
    """DAG's model calls, keeping each image's last iterate.

    adv-lib's DAG returns the clean image where it never fools ``adv_threshold`` of the
    pixels, and passes the model only the images not fooled yet (in batch order). This
    forward follows that set with DAG's own criterion (the difference of logits is
    negative) and records the last input of each image, for the fallback of
    :meth:`AdvLibAttack._run`. Where the rows stop matching, it stops recording.
    """

    def __init__(
        self,
        forward: CheckedForward,
        images: Tensor,
        labels: Tensor,
        masks: Tensor,
        kwargs: dict[str, Any],
    ) -> None:
        self.forward = forward
        self.last = images.clone()
        self.active = torch.ones(images.shape[0], dtype=torch.bool, device=images.device)
        self.labels, self.masks = labels * masks, masks
        self.sign = -1.0 if kwargs["targeted"] else 1.0
        self.threshold = float(kwargs.get("adv_threshold", 0.99))
        self.tracking = True

    def __call__(self, x: Tensor) -> Tensor:
        logits = self.forward(x)
        rows = self.active.nonzero().squeeze(1)
        if not self.tracking or rows.numel() != x.shape[0]:
            self.tracking = False
            return logits
        with torch.no_grad():
            self.last[rows] = x.detach().to(self.last.dtype)
            labels, masks = self.labels[rows], self.masks[rows]
            dl = self.sign * _difference_of_logits(logits.detach(), labels)
            fooled = ((dl < 0) & masks).flatten(1).sum(1) / masks.flatten(1).sum(1)
            self.active[rows[fooled >= self.threshold]] = False
        return logits


def _difference_of_logits(logits: Tensor, labels: Tensor) -> Tensor:
    """The label's logit minus the largest other logit, per pixel (adv-lib's DL)."""
    own = logits.gather(1, labels.unsqueeze(1)).squeeze(1)
    others = logits.scatter(1, labels.unsqueeze(1), float("-inf")).amax(dim=1)
    return own - others


class AdvLibAttack(Attack):
    """An adv-lib segmentation attack, projected onto the eps ball (see the module docstring).

    Its parameters and defaults are adv-lib's (number of steps included), except ``eps``
    (robustseg's 0.01) and ``norm`` (the entry's first norm in :data:`ENTRIES`).

    Args:
        function: the function's name in ``adv_lib.attacks.segmentation`` (``alma_prox``,
            ``asma``, ``dag``, ``pdgd``, ``pdpgd``).
        steps: the number of iterations (``num_steps`` / ``max_iter``, >= 1); ``None``
            for adv-lib's default.
        compile: let ``torch.compile``'d functions compile (ALMA prox's proximal
            operator); off by default (minutes on a CPU for the first call).
        **kwargs: the arguments of :class:`~robustseg.attacks.Attack` (``norm`` one of
            the entry's norms) and the function's own (``adv_threshold``, ``lr_init``,
            ``γ`` / ``gamma`` ...).

    Raises:
        ConfigError: an unknown function, an argument it does not take or of the wrong
            type, a norm it does not support, ``steps < 1``, or an untargeted ASMA.
        MissingDependencyError: adv-lib is not installed.
    """

    def __init__(
        self, function: str, *, steps: int | None = None, compile: bool = False, **kwargs: Any
    ) -> None:
        self.name = f"advlib:{function}"
        if self.name not in ENTRIES:
            names = ", ".join(ENTRIES)
            raise ConfigError(f"Unknown adv-lib attack '{function}'", hint=f"supported: {names}")
        self.entry = entry = ENTRIES[self.name]
        common = {key: kwargs.pop(key) for key in _COMMON if key in kwargs}
        common["norm"] = check_norm(common.get("norm", entry.norms[0]), choices=entry.norms)
        if entry.targeted_only:
            self._force_targeted(common)
        super().__init__(**common)
        self.compile = check_bool("compile", compile)
        self._function: Callable[..., Tensor] = getattr(import_advlib(), entry.function)
        parameters = dict(inspect.signature(self._function).parameters)
        steps = parameters[entry.steps_argument].default if steps is None else steps
        self.steps = check_int("steps", steps, minimum=1)
        self.kwargs = self._advlib_kwargs(kwargs, parameters)

    def _force_targeted(self, common: dict[str, Any]) -> None:
        """ASMA runs targeted: refuse ``targeted=False``, default the target."""
        if "targeted" in common and not check_bool("targeted", common["targeted"]):
            raise ConfigError(
                f"Expected attack '{self.name}' to be targeted, but got targeted=False",
                hint="ASMA ascends the logits of its labels, so untargeted it would push "
                "predictions towards the ground truth; use advlib:pdpgd or advlib:dag",
            )
        if common.get("target") is None:
            common["target"] = ASMA_DEFAULT_TARGET

    def _advlib_kwargs(
        self, given: dict[str, Any], parameters: dict[str, inspect.Parameter]
    ) -> dict[str, Any]:
        """The function's own keyword arguments, in adv-lib's spelling, checked."""
        accepted = [n for n in parameters if n not in (*_OWN, self.entry.steps_argument)]
        out = {}
        for key, value in given.items():
            name = _advlib_name(key)
            if name not in accepted:
                raise ConfigError(
                    f"Unknown argument `{key}` for attack '{self.name}'",
                    hint=f"adv_lib {self.entry.function} accepts: steps, compile, "
                    f"{', '.join(accepted)}",
                )
            out[name] = _check_value(key, value, parameters[name])
        return dict(sorted(out.items()))

    def _parameters(self) -> dict[str, Any]:
        return {"steps": self.steps, "compile": self.compile, "kwargs": dict(self.kwargs)}

    def _check_classes(self, num_classes: int) -> None:
        """Refuse a model with fewer classes than the entry supports (in its norm)."""
        entry = self.entry
        needed = entry.needed_classes(self.norm, self.targeted)
        if num_classes < needed:
            mode = "targeted" if self.targeted else "untargeted"
            norm = "L-inf" if self.norm == "linf" else "L2"
            raise ConfigError(
                f"Expected a model with at least {needed} classes for the {mode} {norm} "
                f"attack '{self.name}', but the model predicts {num_classes}: "
                f"{entry.classes_reason}",
                hint="on such models use robustseg's own attacks (pgd, apgd, sea)",
            )

    def _call_kwargs(self) -> dict[str, Any]:
        """Everything the function gets besides model, inputs, labels and masks."""
        kwargs: dict[str, Any] = {self.entry.steps_argument: self.steps, "targeted": self.targeted}
        p = float("inf") if self.norm == "linf" else 2.0
        if self.entry.function == "pdpgd":
            kwargs["norm"] = p
        elif self.entry.function == "dag":
            kwargs["p"] = p
        return {**kwargs, **self.kwargs}

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        with torch.no_grad():
            num_classes = int(forward(images).shape[1])  # the first forward: checks
        self._check_classes(num_classes)
        masks = labels != self.ignore_index
        advlib_labels = labels.masked_fill(~masks, num_classes)
        with contextlib.nullcontext() if self.compile else _eager():
            adv = self._run(forward, images, advlib_labels, masks, rng)
        return project_(adv.detach().to(images.dtype), images, self.eps, self.norm)

    def _run(
        self,
        forward: CheckedForward,
        images: Tensor,
        labels: Tensor,
        masks: Tensor,
        rng: RandomSource,
    ) -> Tensor:
        """The function's result: for the batch, or image by image (see the module)."""
        randomised = bool(self.kwargs.get("random_init", 0))
        if rng.sample_ids is None or not (self.entry.couples_batch or randomised):
            with _seeded(self.seed, images.device):
                return self._call(forward, images, labels, masks)
        adv = torch.empty_like(images)
        for i, sample_id in enumerate(rng.sample_ids):
            one = slice(i, i + 1)
            with _seeded(derive_seed(self.seed, sample_id), images.device):
                adv[one] = self._call(forward, images[one], labels[one], masks[one])
        return adv

    def _call(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, masks: Tensor
    ) -> Tensor:
        """One call of the function; DAG falls back to its last iterate where it failed."""
        kwargs = self._call_kwargs()
        if self.entry.function != "dag":
            return self._function(forward, images, labels, masks=masks, **kwargs)
        tracked = _LastIterate(forward, images, labels, masks, kwargs)
        adv = self._function(tracked, images, labels, masks=masks, **kwargs)
        if not tracked.tracking:
            return adv
        failed = tracked.active.view(-1, 1, 1, 1)
        return torch.where(failed, tracked.last.clamp(0.0, 1.0), adv)


def strong_min_classes(entry: AdvLibEntry) -> int | None:
    """From how many test classes ``strong`` adds the entry (``None``: never).

    The untargeted entries whose default norm is L-inf (the bench's threat model), on at
    least :data:`STRONG_MIN_CLASSES` classes and as many as the entry needs.
    """
    if entry.norms[0] != "linf" or entry.targeted_only:
        return None
    return max(STRONG_MIN_CLASSES, entry.min_classes)


def _factory(name: str, entry: AdvLibEntry) -> Callable[..., AdvLibAttack]:
    def create(**kwargs: Any) -> AdvLibAttack:
        return AdvLibAttack(entry.function, **kwargs)

    # What the bench reads (the attributes of Attack).
    create.iteration_argument = "steps"  # type: ignore[attr-defined]
    create.min_classes = entry.min_classes  # type: ignore[attr-defined]
    create.strong_min_classes = strong_min_classes(entry)  # type: ignore[attr-defined]
    create.requires = "adv_lib"  # type: ignore[attr-defined]
    create.__name__ = create.__qualname__ = name.replace(":", "_")
    create.__doc__ = (
        f"adv_lib.attacks.segmentation.{entry.function}: {entry.description}, projected "
        f"onto the eps ball (see AdvLibAttack).\n\nNorms: {', '.join(entry.norms)}; "
        f"classes: {entry.classes_text()}.\n"
        "Keyword arguments: AdvLibAttack's (steps, compile), Attack's (eps, norm, seed ...)\n"
        "and the function's own."
    )
    return create


for _name, _entry in ENTRIES.items():
    ATTACKS.register(
        _name,
        description=f"adv-lib {_entry.description}; projected onto the eps ball "
        f"({_entry.classes_text()} classes).",
        obj=_factory(_name, _entry),
    )
