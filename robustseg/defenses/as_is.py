"""``as-is``: no training; the matrix row is the given model, evaluated as it is."""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from robustseg.defenses.base import Defense, SampleIds
from robustseg.errors import ConfigError
from robustseg.registry import DEFENSES

if TYPE_CHECKING:
    from robustseg.attacks.base import Attack

__all__ = ["AsIs"]

_HINT = "robustseg.engine.prepare_as_is(model, out_dir) saves the model as its own checkpoint"


@DEFENSES.register("as-is", description="No training: the given model, evaluated as it is.")
class AsIs(Defense):
    """The given model as it is: no training, no threat model.

    ``robustseg bench --defenses as-is`` measures a model you bring (a pretrained or
    deployed one) under every attack and eps, next to what the other defenses make of it.
    The engine does not train it: :func:`robustseg.engine.prepare_as_is` saves the model
    once as the checkpoint its cells are evaluated with, and
    :func:`robustseg.engine.train` refuses it. An ``attack`` argument is accepted (so a grid
    can pass the same one to every defense) but ignored.

    Args:
        attack: ignored.

    Example:
        >>> from robustseg import DEFENSES
        >>> defense = DEFENSES.create("as-is")
        >>> defense.trains, defense.describe()
        (False, {'name': 'as-is', 'attack': None})
    """

    name = "as-is"
    uses_attack = False
    trains = False

    def __init__(self, *, attack: Attack | Mapping[str, Any] | str | None = None) -> None:
        super().__init__(attack=attack)

    def objective(
        self,
        model: nn.Module,
        images: torch.Tensor,
        labels: torch.Tensor,
        adv: torch.Tensor,
        *,
        sample_ids: SampleIds = None,
    ) -> dict[str, torch.Tensor]:
        """Refused: ``as-is`` has no training loss (so :meth:`loss` raises too).

        Raises:
            ConfigError: always.
        """
        raise ConfigError(
            "Defense 'as-is' has no training loss: its model is not trained", hint=_HINT
        )

    def params(self) -> dict[str, Any]:
        """No parameters (``as-is`` uses no labels, so no ``ignore_index`` either)."""
        return {}
