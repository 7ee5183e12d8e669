"""Mapping a model's own classes onto a dataset's: :class:`ClassMap`.

An ADE20K model has 150 classes; a free-space dataset has two. ``class_map`` says which model
classes make each dataset class, and the dataset class's logit is the ``logsumexp`` of its
model classes' logits: its softmax probability is the sum of theirs, so the argmax, the
cross-entropy and its gradients (what attacks and defenses use) stay meaningful.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import nn

from robustseg.errors import ConfigError
from robustseg.validation import close_names

__all__ = ["ClassMap"]

_REST = "*"


def _entries(class_map: Any, num_classes: int) -> list[list[Any]]:
    """The model-class entries of every dataset class, from a list or a ``{index: ...}`` dict."""
    if isinstance(class_map, Mapping):
        items: list[Any] = [None] * num_classes
        for key, value in class_map.items():
            text = str(key)
            if not text.lstrip("-").isdigit() or not 0 <= int(text) < num_classes:
                raise ConfigError(
                    f"Expected the keys of `class_map` to be dataset class indices 0.."
                    f"{num_classes - 1}, but got {key!r}"
                )
            items[int(text)] = value
    elif isinstance(class_map, Sequence) and not isinstance(class_map, str):
        items = list(class_map)
    else:
        raise ConfigError(
            "Expected argument `class_map` to be a list (one entry per dataset class) or a "
            f"dict {{dataset class index: model classes}}, but got {type(class_map).__name__}"
        )
    if len(items) != num_classes or any(item is None for item in items):
        raise ConfigError(
            f"Expected `class_map` to give model classes for each of the {num_classes} dataset "
            f"classes, but got {class_map!r}"
        )
    return [list(item) if isinstance(item, (list, tuple)) else [item] for item in items]


class ClassMap(nn.Module):
    """Dataset-class logits from a model's own class logits.

    Args:
        class_map: one entry per dataset class (a list, or a dict keyed by dataset class
            index): a model class name (from the model's ``id2label``), a model class index,
            ``"*"`` (every model class no other entry names), or a list of those. Model classes
            named nowhere (and no ``"*"``) do not count for any dataset class.
        num_classes: the dataset's number of classes.
        model_classes: the model's class names, in output order.

    Raises:
        ConfigError: a malformed map, a name or index the model lacks (the message lists the
            model's classes), a name the model gives to several classes, a model class given
            to two dataset classes, or an empty group.

    Example:
        >>> import torch
        >>> mapping = ClassMap(["*", ["floor", "road"]], 2, ["wall", "floor", "sky", "road"])
        >>> mapping.groups
        [[0, 2], [1, 3]]
        >>> mapping(torch.zeros(1, 4, 2, 2)).shape
        torch.Size([1, 2, 2, 2])
    """

    def __init__(self, class_map: Any, num_classes: int, model_classes: Sequence[str]) -> None:
        super().__init__()
        self.model_classes = [str(name) for name in model_classes]
        entries = _entries(class_map, num_classes)
        groups: list[list[int] | None] = []
        taken: dict[int, int] = {}
        for target, entry in enumerate(entries):
            if _REST in entry:
                groups.append(None)
                continue
            indices = [self._index(item) for item in entry]
            for index in indices:
                if index in taken and taken[index] != target:
                    raise ConfigError(
                        f"Expected each model class in at most one `class_map` entry, but "
                        f"'{self.model_classes[index]}' is given to dataset classes "
                        f"{taken[index]} and {target}"
                    )
                taken[index] = target
            groups.append(sorted(set(indices)))
        rest = [i for i in range(len(self.model_classes)) if i not in taken]
        self.groups = [group if group is not None else rest for group in groups]
        empty = [i for i, group in enumerate(self.groups) if not group]
        if empty:
            raise ConfigError(
                f"Expected every dataset class of `class_map` to get model classes, but class "
                f"{empty[0]} gets none ('*' matches no class that is left)"
            )

    def _index(self, item: Any) -> int:
        count = len(self.model_classes)
        if isinstance(item, int) and not isinstance(item, bool):
            if 0 <= item < count:
                return item
            raise ConfigError(
                f"Expected model class indices in `class_map` to be in 0..{count - 1}, but got "
                f"{item}"
            )
        if isinstance(item, str) and item in self.model_classes:
            indices = [i for i, name in enumerate(self.model_classes) if name == item]
            if len(indices) > 1:
                raise ConfigError(
                    f"`class_map` names the model class {item!r}, but the model's id2label "
                    f"gives that name to classes {indices}: ambiguous",
                    hint=f"name those classes by index in class_map (e.g. {indices})",
                )
            return indices[0]
        close = close_names(str(item), self.model_classes, n=3)
        more = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        shown = ", ".join(self.model_classes[:40]) + (" ..." if count > 40 else "")
        raise ConfigError(
            f"Expected `class_map` to name classes of the model, but it has no class "
            f"{item!r}.{more}",
            hint=f"the model's {count} classes: {shown}",
        )

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        """``[B, num_classes, h, w]`` dataset-class logits of model logits ``[B, M, h, w]``.

        Raises:
            ConfigError: the model returned another number of classes than it declares.
        """
        if logits.shape[1] != len(self.model_classes):
            raise ConfigError(
                f"Expected model logits with {len(self.model_classes)} classes for `class_map`, "
                f"but got shape {list(logits.shape)}"
            )
        return torch.stack([torch.logsumexp(logits[:, g], dim=1) for g in self.groups], dim=1)
