"""derive_seed: integers as before, strings hashed stably, anything else refused by name."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from robustseg.errors import ConfigError
from robustseg.seeding import derive_seed


def test_integer_parts_give_the_recorded_seeds() -> None:
    # Recorded before strings were accepted: integer streams keep their numbers.
    assert derive_seed(0) == 16294208416658607535
    assert derive_seed(0, 1) == 627405149472732430
    assert derive_seed(3, 7, 2) == 9421490857067840763
    assert derive_seed(0, 1) == derive_seed(0, np.int64(1)) == derive_seed(0, torch.tensor(1))
    assert derive_seed(3, 7, 2) != derive_seed(3, 2, 7)


def test_strings_are_hashed_stably_across_processes() -> None:
    here = derive_seed(5, "noise", 3)
    code = "from robustseg.seeding import derive_seed; print(derive_seed(5, 'noise', 3))"
    other = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={"PYTHONHASHSEED": "123", "PYTHONPATH": ":".join(sys.path)},
    )
    assert int(other.stdout) == here
    assert derive_seed(5, "noise") != derive_seed(5, "start") != derive_seed(5, 0)
    assert derive_seed("run-a") != derive_seed("run-b")


@pytest.mark.parametrize("bad", [1.5, None, True, [1], torch.tensor([1, 2])])
def test_other_parts_are_refused_by_position(bad: object) -> None:
    with pytest.raises(ConfigError, match=r"part 2 of derive_seed to be an int or a str"):
        derive_seed(0, 1, bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"`seed` of derive_seed"):
        derive_seed(bad)  # type: ignore[arg-type]
