"""Contract tests for plugin authors, shipped with robustseg and run as a pytest plugin.

Every registered component follows the contract of its kind: attacks, attack losses,
defenses, distances, datasets and models. The checks live here, so a plugin runs them on
its own entries from its own repository::

    pytest --robustseg-contracts=robustseg-trades      # a distribution's entries
    pytest --robustseg-contracts=my_plugin,robustseg   # a module's, and the built-ins

The option (``--robustseg-contracts=SOURCE[,SOURCE...]``, a distribution name as in
``robustseg plugins``, the top-level module of its entries, or ``robustseg`` for the
built-ins) comes with the pytest plugin :mod:`robustseg.testing.plugin`, registered through
the ``pytest11`` entry point of robustseg's distribution; it adds the contract modules
below to the run, parametrised over the selected entries only. Without the option the
plugin does nothing. Set it in your ``pyproject.toml`` to run the contracts with every
``pytest``::

    [tool.pytest.ini_options]
    addopts = "--robustseg-contracts=my-plugin"

The contract modules (``contract_attacks``, ``contract_attack_losses``,
``contract_defenses``, ``contract_distances``, ``contract_datasets``,
``contract_models``) hold pytest test functions; robustseg's own test suite imports them,
so built-ins and plugins meet one contract. This package imports pytest: it is imported
by pytest only, never by ``import robustseg``. docs/plugins.md states each contract.
"""

from robustseg.testing.selection import KINDS, contract_names, select_sources

__all__ = ["KINDS", "contract_names", "select_sources"]
