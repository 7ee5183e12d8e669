"""The attack contract (robustseg.testing.contract_attacks) over every entry of ``ATTACKS``,
plugin attacks included, and the built-ins that must be there."""

from __future__ import annotations

from robustseg import ATTACKS
from robustseg.testing.contract_attacks import *  # noqa: F403  (the contract's tests)
from robustseg.testing.contract_attacks import NAMES


def test_builtins_registered() -> None:
    for name in ("fgsm", "pgd", "bim", "segpgd", "cospgd"):
        assert name in NAMES
    assert ATTACKS.get("pgd").__module__ == "robustseg.attacks.pgd"
