"""robustseg's contract tests run on this plugin's entries.

``pytest`` in this directory's parent runs them: its ``pyproject.toml`` sets
``--robustseg-contracts=robustseg-trades`` (robustseg's pytest plugin), which adds the
contract modules of ``robustseg.testing`` parametrised over ``trades`` (defense contract)
and ``trades-kl`` (attack-loss contract) only. These tests check that selection.
"""

from __future__ import annotations

from robustseg.testing import contract_names


def test_the_contracts_run_on_this_plugins_entries_only() -> None:
    assert contract_names("defenses") == ["trades"]
    assert contract_names("attack_losses") == ["trades-kl"]
    for kind in ("attacks", "distances", "datasets", "models"):
        assert contract_names(kind) == [], kind


def test_trades_is_described_by_its_attribute() -> None:
    from robustseg import DEFENSES, LOSSES

    assert DEFENSES.describe("trades").startswith("TRADES (Zhang et al. 2019)")
    assert LOSSES.describe("trades-kl").endswith("mean over valid pixels.")
