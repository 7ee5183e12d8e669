"""Fitted attacks: one perturbation learnt on training images, applied to others.

A universal perturbation or an adversarial patch is *fitted* once, on batches of a
training split, and then *applied* to held-out images::

    attack = ATTACKS.create("universal", eps=0.03, steps=100)
    attack.fit(model, train_batches)        # iterable of (images [B,3,H,W], labels [B,H,W])
    adv = attack(model, test_images, test_labels)
    attack.save("universal.safetensors")    # + universal.json: describe() and the fit

The per-batch contract of :class:`~robustseg.attacks.base.Attack` holds when applying:
detached images in [0, 1], same shape and dtype, inside the attack's ``eps`` ball; the
model's mode, flags and gradients untouched (applying does not run the model at all).
Calling an attack that is neither fitted nor loaded raises a
:class:`~robustseg.errors.ConfigError`.

The protocol, for subclasses (``universal``, ``patch``):

- The learnt state is a dict of tensors, :attr:`FittedAttack.state`; its
  ``"perturbation"`` entry is the main learnt tensor (the universal perturbation, the
  patch image), returned by :attr:`~FittedAttack.perturbation`. Subclasses may keep more
  entries (a mask ...). :meth:`~FittedAttack.save` / :meth:`~FittedAttack.load` store
  every entry; :meth:`~FittedAttack.fit_digest` hashes them all.
- :meth:`FittedAttack.fit` owns the loop: it validates the model and each batch, moves
  the batch to the model's device, resolves targeted goals (the batch's target mask
  becomes the loss labels), guards the model as an attack call does, and calls the two
  hooks a subclass implements:

  - ``_init_state(images, rng) -> dict[str, Tensor]``: the initial state, from the first
    training batch (its shape, dtype and device);
  - ``_fit_step(forward, images, labels, step, rng) -> None``: one optimisation step on
    one batch (``step`` is 1-based, up to :attr:`~FittedAttack.fit_steps`), updating
    :attr:`~FittedAttack.state` in place; ``forward`` is a checked forward of the model,
    ``labels`` the loss labels (the target mask when targeted).

  One step takes one batch; the batches are iterated again (epochs) until the steps are
  done, so a list or a ``DataLoader`` serves any number of steps. ``rng`` is one
  :class:`~robustseg.seeding.RandomSource` seeded with ``seed`` for the whole fit: the
  fitted state is a function of the seed, the model and the batches in their order.
- Applying: ``_apply(images, labels, rng) -> adv`` (without gradients) returns the
  adversarial images; ``labels`` are the ground truth (a patch may be placed on free
  space) and ``rng`` is seeded per image with ``sample_ids`` as in every attack, so
  random placements do not depend on batch-mates. A ``target_mask`` at call time is
  refused: the goal is part of the fit.

:meth:`~FittedAttack.describe` reports the construction parameters (``steps`` included);
it does not change when fitting, so a cache keys the fit on it and keys applied results
on it plus :meth:`~FittedAttack.fit_digest`. :attr:`~FittedAttack.fit_info` records how
the state was fitted (steps, batches, images); both go into the JSON sidecar of
:meth:`~FittedAttack.save`, and :func:`~robustseg.attacks.fitted_files.load_fitted`
rebuilds an attack from the files (:mod:`robustseg.attacks.fitted_files`).
"""

from __future__ import annotations

import os
from abc import abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Self

import torch
from torch import Tensor, nn

from robustseg._precision import amp_context
from robustseg.attacks._fit_batches import cycle_batches, model_device, unpack_batch
from robustseg.attacks.base import Attack
from robustseg.attacks.checks import check_attack_images, check_labels
from robustseg.attacks.fitted_files import load_state, save_state, state_digest
from robustseg.attacks.forward import CheckedForward, attack_guard
from robustseg.errors import ConfigError
from robustseg.seeding import RandomSource
from robustseg.validation import check_int

__all__ = ["PERTURBATION", "FittedAttack"]

#: The key of the main learnt tensor in :attr:`FittedAttack.state`.
PERTURBATION = "perturbation"


class FittedAttack(Attack):
    """Base class of attacks fitted on training images and applied to others.

    See the module docstring for the protocol. Subclasses implement
    :meth:`_init_state`, :meth:`_fit_step` and :meth:`_apply`.

    Args:
        steps: the optimisation steps of :meth:`fit` (one batch each).
        **common: eps, norm, seed, targeted, target, free_class, ignore_index, amp (see
            :class:`~robustseg.attacks.base.Attack`).

    Raises:
        ConfigError: an invalid argument, naming it.
    """

    #: A fitted attack is fitted on the training split; Patch declares ``"patch"``.
    threat_family = "universal"
    #: ``steps`` counts the fit's optimisation steps (not iterations per image).
    iteration_argument = "steps"

    @classmethod
    def iterations_per_image(cls, args: Mapping[str, Any]) -> int | None:
        """``None``: the fit's steps are not spent per image (not compared to others)."""
        return None

    def __init__(self, *, steps: int = 100, **common: Any) -> None:
        super().__init__(**common)
        self.steps = check_int("steps", steps, minimum=1)
        self.state: dict[str, Tensor] | None = None
        self.fit_info: dict[str, Any] | None = None
        #: The steps of the current (or last) :meth:`fit`: ``steps`` unless overridden.
        self.fit_steps = self.steps

    # ------------------------------------------------------------------ to implement
    @abstractmethod
    def _init_state(self, images: Tensor, rng: RandomSource) -> dict[str, Tensor]:
        """The initial learnt state (``"perturbation"`` at least), like the first batch."""

    @abstractmethod
    def _fit_step(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, step: int, rng: RandomSource
    ) -> None:
        """One optimisation step on one training batch, updating :attr:`state` in place."""

    @abstractmethod
    def _apply(self, images: Tensor, labels: Tensor, rng: RandomSource) -> Tensor:
        """The adversarial images: the learnt state applied to ``images`` (no gradients)."""

    def _perturb(
        self, forward: CheckedForward, images: Tensor, labels: Tensor, rng: RandomSource
    ) -> Tensor:
        """Applying never runs the model: :meth:`__call__` calls :meth:`_apply` instead."""
        return self._apply(images, labels, rng)

    def _parameters(self) -> dict[str, Any]:
        return {"steps": self.steps}

    # ------------------------------------------------------------------ fitting
    @property
    def is_fitted(self) -> bool:
        """Whether a state was fitted or loaded."""
        return self.state is not None

    @property
    def perturbation(self) -> Tensor | None:
        """The main learnt tensor (the universal perturbation, the patch), or ``None``."""
        return None if self.state is None else self.state[PERTURBATION]

    def fit(
        self,
        model: nn.Module,
        batches: Iterable[tuple[Tensor, Tensor]],
        *,
        steps: int | None = None,
    ) -> Self:
        """Learn the perturbation on training batches (replacing any earlier state).

        Args:
            model: the model to fool (a :class:`~robustseg.models.SegModel` or any module
                returning dense logits), in the mode it should be attacked in.
            batches: ``(images [B, 3, H, W] in [0, 1], labels [B, H, W])`` pairs, iterated
                again while steps remain (a list or a ``DataLoader``).
            steps: the number of optimisation steps (one batch each), instead of the
                attack's ``steps``.

        Returns:
            The attack itself, fitted.

        Raises:
            ConfigError: a bad model, batch, label values or ``steps``; no batches.
            AttackError: the model outputs NaN or constant logits.
        """
        if not isinstance(model, nn.Module):
            raise ConfigError(
                f"Expected `model` to be a torch.nn.Module, but got {type(model).__name__}"
            )
        total = self.steps if steps is None else check_int("steps", steps, minimum=1)
        self.fit_steps = total
        previous = self.state, self.fit_info
        try:
            with attack_guard(model), torch.inference_mode(False), torch.enable_grad():
                self.fit_info = self._fit_loop(model, batches, total)
        except BaseException:
            self.state, self.fit_info = previous  # a failed fit leaves the earlier state
            raise
        return self

    def fit_on(
        self,
        model: nn.Module,
        dataset: Any,
        *,
        batch_size: int,
        limit: int | None = None,
        steps: int | None = None,
    ) -> Self:
        """:meth:`fit` on the first ``limit`` items of ``dataset`` (all when ``None``), in
        order, in batches of ``batch_size``, with ``model`` in eval mode as it is evaluated
        (in train mode the fit's forwards would update its BatchNorm statistics).

        Returns:
            The attack itself, fitted.
        """
        from torch.utils.data import DataLoader, Subset

        from robustseg._modes import eval_mode

        items = dataset if limit is None else Subset(dataset, range(min(limit, len(dataset))))
        with eval_mode(model):
            return self.fit(model, DataLoader(items, batch_size=batch_size), steps=steps)

    def _fit_loop(self, model: nn.Module, batches: Iterable[Any], total: int) -> dict[str, Any]:
        """The ``total`` steps of :meth:`fit` (model guarded); returns :attr:`fit_info`."""
        rng: RandomSource | None = None
        first_pass = [0, 0]  # batches, images
        for step, (passes, batch) in zip(range(1, total + 1), cycle_batches(batches), strict=False):
            images, labels = self._fit_batch(model, batch, step)
            if rng is None:
                rng = RandomSource(self.seed, None, images.device)
                self.state = self._init_state(images, rng)
            if passes == 0:
                first_pass = [first_pass[0] + 1, first_pass[1] + images.shape[0]]
            forward = CheckedForward(model, {"labels": labels}, ignore_index=self.ignore_index)
            with amp_context(self.amp, images.device):
                self._fit_step(forward, images, labels, step, rng)
        return {"steps": total, "batches": first_pass[0], "images": first_pass[1]}

    def _fit_batch(self, model: nn.Module, batch: Any, step: int) -> tuple[Tensor, Tensor]:
        """A training batch checked, on the model's device, with its loss labels."""
        images, labels = unpack_batch(batch, step)
        check_attack_images(images)
        labels = check_labels(labels, images)
        device = model_device(model, images)
        images, labels = images.detach().to(device), labels.to(device)
        goal = self._resolve_target(labels, None, images)
        return images, labels if goal is None else goal

    # ------------------------------------------------------------------ applying
    def __call__(
        self,
        model: nn.Module,
        images: Tensor,
        labels: Tensor,
        *,
        target_mask: Tensor | None = None,
        sample_ids: Sequence[int] | Tensor | None = None,
    ) -> Tensor:
        """Apply the fitted state to a batch (the model is not run).

        Args:
            model: the attacked model (checked to be a module; not called).
            images: ``[B, 3, H, W]`` float32 or float64 in [0, 1].
            labels: ``[B, H, W]`` ground truth (a patch may be placed by it).
            target_mask: refused: the goal of a fitted attack is part of its fit.
            sample_ids: one int per image: image ``i``'s random draws (placements) come
                from a generator seeded by ``(seed, sample_ids[i])``.

        Returns:
            Detached adversarial images like ``images``, in [0, 1] and in the eps ball.

        Raises:
            ConfigError: not fitted; a ``target_mask``; bad images, labels or sample ids.
        """
        if self.state is None:
            raise ConfigError(
                f"The fitted attack '{self.name}' has no learnt state: fit it on training "
                "images first",
                hint="attack.fit(model, train_batches), or attack.load(path) of a saved state",
            )
        if target_mask is not None:
            raise ConfigError(
                f"Got `target_mask` for the fitted attack '{self.name}', which applies the "
                "perturbation it learnt",
                hint="give the goal at construction (target=...) and fit again",
            )
        images, checks, ids = self._check_call(model, images, labels, None, sample_ids)
        rng = RandomSource(self.seed, ids, images.device)
        with torch.no_grad():
            return self._apply(images, checks["labels"], rng).detach()

    # ------------------------------------------------------------------ persistence
    def fit_digest(self) -> str:
        """SHA-256 of the learnt state (every entry's name, dtype, shape and bytes).

        Raises:
            ConfigError: not fitted.
        """
        return state_digest(self.require_state("fit_digest"))

    def require_state(self, what: str) -> dict[str, Tensor]:
        """The learnt state, for ``what`` (words for the error: ``"apply"``, ...).

        Raises:
            ConfigError: not fitted nor loaded.
        """
        if self.state is None:
            raise ConfigError(
                f"Cannot {what}: the fitted attack '{self.name}' has no learnt state: fit "
                "it on training images first",
                hint="attack.fit(model, train_batches), or attack.load(path) of a saved state",
            )
        return self.state

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the learnt state to ``path`` (safetensors) and its JSON sidecar.

        The sidecar (:func:`~robustseg.attacks.fitted_files.sidecar_path`) holds
        ``describe()``, :attr:`fit_info` and :meth:`fit_digest`; both files are written
        atomically (:func:`~robustseg.attacks.fitted_files.save_state`).

        Returns:
            ``path``.

        Raises:
            ConfigError: not fitted, or ``path`` ends in ``.json`` (the sidecar's name).
            RobustSegError: the files cannot be written.
        """
        return save_state(self, path)

    def load(self, path: str | os.PathLike[str]) -> Self:
        """Read a state written by :meth:`save` (of an attack described the same way).

        Raises:
            ConfigError: a missing or unreadable file, a sidecar that does not match its
                own digest (damaged or edited), a sidecar whose description differs from
                this attack's (naming the parameters), or tensors whose digest is not the
                sidecar's.
        """
        load_state(self, path)
        return self
