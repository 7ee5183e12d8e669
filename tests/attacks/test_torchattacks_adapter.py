"""The ``ta:<ClassName>`` adapter: listing, arguments, lazy import, modes, unsupported classes."""

from __future__ import annotations

import contextlib
import inspect
import io
import subprocess
import sys
import warnings

import pytest
import torch
from attack_helpers import make_batch, make_tiny, require_torchattacks

from robustseg import ATTACKS
from robustseg.attacks.torchattacks_adapter import (
    INSTALL_HINT,
    SUPPORTED,
    UNSUPPORTED,
    TorchAttack,
)
from robustseg.errors import ConfigError, MissingDependencyError


def test_supported_classes_are_listed() -> None:
    listed = ATTACKS.list("ta:*")
    assert set(listed) == {f"ta:{n}" for n in SUPPORTED}
    assert {"ta:PGD", "ta:FGSM", "ta:BIM", "ta:TPGD", "ta:PGDL2"} <= set(listed)
    assert not set(SUPPORTED) & set(UNSUPPORTED)


def test_torchattacks_is_imported_lazily() -> None:
    code = (
        "import sys; from robustseg import ATTACKS; names = ATTACKS.list(); "
        "assert 'ta:PGD' in names; ATTACKS.create('pgd'); "
        "print('torchattacks' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "False"


def test_missing_torchattacks(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "torchattacks", None)  # makes the import fail
    with pytest.raises(MissingDependencyError) as info:
        ATTACKS.create("ta:PGD")
    assert info.value.hint == INSTALL_HINT == "pip install --no-deps torchattacks scipy tqdm"


def test_keyword_arguments_pass_through() -> None:
    require_torchattacks()
    attack = ATTACKS.create("ta:MIFGSM", eps=0.02, steps=4, decay=0.5, alpha=0.01)
    assert attack.describe()["kwargs"] == {"alpha": 0.01, "decay": 0.5, "steps": 4}
    assert attack.norm == "linf" and ATTACKS.create("ta:PGDL2", eps=0.5).norm == "l2"
    model = make_tiny()
    images, labels = make_batch(2)
    built = attack._build(_forward(model, labels), images.device)
    assert (built.eps, built.steps, built.decay, built.alpha) == (0.02, 4, 0.5, 0.01)
    pi = ATTACKS.create("ta:PIFGSM", eps=0.02, steps=3)  # renamed for PIFGSM
    built_pi = pi._build(_forward(model, labels), images.device)
    assert (built_pi.max_epsilon, built_pi.num_iter_set) == (0.02, 3)


def _forward(model: torch.nn.Module, labels: torch.Tensor) -> object:
    from robustseg.attacks.forward import CheckedForward

    return CheckedForward(model, {"labels": labels}, ignore_index=255)


def test_bad_keyword_arguments() -> None:
    require_torchattacks()
    with pytest.raises(ConfigError, match=r"Unknown argument `decay` for attack 'ta:PGD'"):
        ATTACKS.create("ta:PGD", decay=1.0)
    with pytest.raises(ConfigError, match=r"`steps` to be an int >= 1"):
        ATTACKS.create("ta:PGD", steps=0)
    with pytest.raises(ConfigError, match=r"`alpha` to be a finite float > 0"):
        ATTACKS.create("ta:PGD", alpha=-0.1)
    with pytest.raises(ConfigError, match=r"`eps` to be a float in \[0, 1\]"):
        ATTACKS.create("ta:PGD", eps=2.0)


def test_unsupported_classes_fail_clearly() -> None:
    with pytest.raises(ConfigError, match=r"torchattacks.APGD does not work on dense"):
        TorchAttack("APGD")
    with pytest.raises(ConfigError, match="Unknown torchattacks class 'Nope'"):
        TorchAttack("Nope")
    assert "ta:APGD" not in ATTACKS


def test_train_mode_is_kept() -> None:
    """torchattacks switches models to eval; the adapter keeps the given mode: in train
    mode BatchNorm uses batch statistics and updates its running mean."""
    require_torchattacks()
    model = make_tiny().train()
    before = model.bn.running_mean.clone()
    images, labels = make_batch(2)
    ATTACKS.create("ta:PGD", steps=2)(model, images, labels)
    assert model.training and model.bn.training
    assert not torch.equal(model.bn.running_mean, before)


def test_ignored_pixels_do_not_count() -> None:
    """Changing the labels of ignored pixels does not change the result."""
    require_torchattacks()
    model = make_tiny()
    images, labels = make_batch(2)
    attack = ATTACKS.create("ta:PGD", steps=3, seed=2)
    first = attack(model, images, labels)
    other = labels.clone()
    other[:, :4, :4] = 255
    other[:, 20:30, 20:30] = 255
    ignored_more = attack(model, images, other)
    assert not torch.equal(first, ignored_more)  # ignoring pixels matters ...
    relabelled = labels.clone()
    relabelled[:, :4, :4] = 255  # ... and ignored pixels' values are irrelevant
    assert torch.equal(attack(model, images, relabelled), first)


# torchattacks classes robustseg does not list, which crash on dense logits.
_CRASHING = [n for n in UNSUPPORTED if UNSUPPORTED[n].startswith(("it indexes", "its", "it one"))]


@pytest.mark.parametrize("name", _CRASHING)
def test_unsupported_classes_indeed_fail_on_dense_logits(name: str) -> None:
    torchattacks = require_torchattacks()
    cls = getattr(torchattacks, name)
    params = inspect.signature(cls.__init__).parameters
    kwargs = {k: v for k, v in {"steps": 2, "n_classes": 3, "max_iter": 2}.items() if k in params}
    model = make_tiny()
    images, labels = make_batch(2, height=24, width=32)  # not square: DIFGSM/TIFGSM
    labels = labels.masked_fill(labels == 255, -100)
    with (
        pytest.raises(Exception),  # noqa: B017 - any failure shows the class is unusable
        contextlib.redirect_stdout(io.StringIO()),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        cls(model, **kwargs)(images, labels)
