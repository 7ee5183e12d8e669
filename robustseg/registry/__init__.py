"""Registries of named components, with lazily discovered entry-point plugins.

One generic :class:`Registry` class is instantiated per kind of component:

========================  ============================  ================================
registry                  entry-point group             what it holds
========================  ============================  ================================
:data:`MODELS`            ``robustseg.models``          ``SegModel`` factories
:data:`DATASETS`          ``robustseg.datasets``        ``SegDataset`` splits
:data:`ATTACKS`           ``robustseg.attacks``         attacks (``attack(model, x, y)``)
:data:`LOSSES`            ``robustseg.attack_losses``   attack losses (``loss="ce"``)
:data:`DEFENSES`          ``robustseg.defenses``        defenses (``defense.loss(...)``)
:data:`DISTANCES`         ``robustseg.distances``       feature distances ``d(a, b)``
:data:`CORRUPTIONS`       ``robustseg.corruptions``     corruptions (``c(x, severity)``)
:data:`CERTIFIERS`        ``robustseg.certifiers``      certifiers (``c(model, x, radius=)``)
========================  ============================  ================================

Built-in entries register with the :meth:`Registry.register` decorator when their module is
imported; the registry imports its built-in modules at first use, so ``import robustseg``
stays cheap. Third-party entries are entry points in the group of their kind, for example
in a plugin's ``pyproject.toml``::

    [project.entry-points."robustseg.defenses"]
    trades = "robustseg_trades:TradesDefense"

They are discovered at the first use of the registry and loaded one by one, in isolation
(:mod:`robustseg.registry.discovery`): a plugin that fails to import is recorded (see
:meth:`Registry.plugins`) and never breaks listing, other entries or the CLI.
``ROBUSTSEG_NO_PLUGINS=1`` turns plugin discovery off;
``ROBUSTSEG_DISABLE_PLUGINS=trades,robustseg.attacks:foo`` disables single entry points.
A component's description is its ``description`` attribute or its docstring's first
sentence (:mod:`robustseg.registry.descriptions`).

The package's modules: :mod:`~robustseg.registry.core` (the :class:`Registry` class),
:mod:`~robustseg.registry.kinds` (the library's registries), ``entries``, ``discovery``,
``descriptions``, ``arguments`` (checked creation arguments), ``suggestions`` and
``specs`` (the creation spec of models). Import from ``robustseg.registry``.

Example:
    >>> from robustseg import ATTACKS
    >>> "pgd" in ATTACKS
    True
    >>> ATTACKS.list("*pgd")
    ['advlib:pdpgd', 'apgd', 'cospgd', 'pgd', 'segpgd']
"""

from __future__ import annotations

from robustseg.registry.arguments import check_arguments
from robustseg.registry.core import Registry
from robustseg.registry.descriptions import DESCRIPTION_ATTRIBUTE, description_of
from robustseg.registry.discovery import DISABLE_PLUGINS_ENV, NO_PLUGINS_ENV, plugins_disabled
from robustseg.registry.entries import BUILTIN_SOURCE, PluginStatus, RegistryEntry
from robustseg.registry.kinds import (
    ATTACKS,
    CERTIFIERS,
    CORRUPTIONS,
    DATASETS,
    DEFENSES,
    DISTANCES,
    LOSSES,
    MODELS,
    REGISTRIES,
)
from robustseg.registry.specs import SPEC_ATTRIBUTE, keeps_created_spec

__all__ = [
    "ATTACKS",
    "BUILTIN_SOURCE",
    "CERTIFIERS",
    "CORRUPTIONS",
    "DATASETS",
    "DEFENSES",
    "DESCRIPTION_ATTRIBUTE",
    "DISABLE_PLUGINS_ENV",
    "DISTANCES",
    "LOSSES",
    "MODELS",
    "NO_PLUGINS_ENV",
    "REGISTRIES",
    "SPEC_ATTRIBUTE",
    "PluginStatus",
    "Registry",
    "RegistryEntry",
    "check_arguments",
    "description_of",
    "keeps_created_spec",
    "plugins_disabled",
]
