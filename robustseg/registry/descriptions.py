"""A component's one-sentence description, as ``robustseg list`` and ``plugins`` show it.

The description of a registered component comes, in this order, from

1. the ``description=`` given to :meth:`Registry.register <robustseg.registry.Registry.register>`;
2. the component's own ``description`` attribute (a class attribute
   ``description = "..."`` defined on the class itself, not inherited, or an attribute
   set on a factory function);
3. the first full sentence of its docstring's first paragraph, never cut mid-sentence
   (the whole paragraph when it holds no sentence end).
"""

from __future__ import annotations

import inspect
import re
from typing import Any

__all__ = ["DESCRIPTION_ATTRIBUTE", "description_of", "first_sentence"]

#: The attribute a plugin component sets to describe itself.
DESCRIPTION_ATTRIBUTE = "description"

# A sentence ends at . ! or ? followed by white space and a capital letter, a quote or a
# backquote; "et al. 2019", "e.g. the" and "v1.2" do not end one.
_SENTENCE_END = re.compile(r"(?<=[.!?])\s+(?=[A-Z`\"'(])")
_ABBREVIATIONS = ("et al.", "e.g.", "i.e.", "cf.", "vs.", "Fig.", "Eq.")


def first_sentence(text: str) -> str:
    """The first full sentence of ``text``'s first paragraph, on one line.

    Args:
        text: a docstring (already dedented) or any text.

    Returns:
        The sentence, or the whole first paragraph when it has no sentence end; ``""`` for
        an empty text.

    Example:
        >>> first_sentence("TRADES, Zhang et al. 2019, applied\\nper pixel. More text.")
        'TRADES, Zhang et al. 2019, applied per pixel.'
    """
    paragraph = re.split(r"\n\s*\n", text.strip(), maxsplit=1)[0]
    joined = " ".join(line.strip() for line in paragraph.splitlines() if line.strip())
    for match in _SENTENCE_END.finditer(joined):
        candidate = joined[: match.start()]
        if not candidate.endswith(_ABBREVIATIONS):
            return candidate
    return joined


def description_of(obj: Any) -> str:
    """The description of a component that was registered without one.

    Args:
        obj: the class or factory function.

    Returns:
        Its own ``description`` attribute when it is a non-empty string, else the first
        sentence of its own docstring (:func:`first_sentence`), else ``""``.
    """
    own = vars(obj) if inspect.isclass(obj) else getattr(obj, "__dict__", {})
    value = own.get(DESCRIPTION_ATTRIBUTE)
    if isinstance(value, str) and value.strip():
        return " ".join(value.split())
    doc = getattr(obj, "__doc__", None)  # its own: a subclass does not inherit it
    return first_sentence(inspect.cleandoc(doc)) if isinstance(doc, str) else ""
