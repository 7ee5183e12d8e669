"""The one input convention of deployed graphs, shared by the onnx entry and the exporter."""

from __future__ import annotations

import pytest
import torch

from robustseg.errors import ConfigError
from robustseg.models.onnx.convention import METADATA_KEYS, InputConvention


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
@pytest.mark.parametrize("channels", ["rgb", "BGR"])
def test_from_graph_inverts_to_graph(channels: str, layout: str) -> None:
    convention = InputConvention("0-255", channels, layout, mean=(120, 110, 100), std=(60, 55, 50))
    x = torch.rand(2, 3, 5, 7)
    graph_input = convention.to_graph(x)
    assert graph_input.shape == ((2, 3, 5, 7) if layout == "nchw" else (2, 5, 7, 3))
    assert torch.allclose(convention.from_graph(graph_input), x, atol=1e-5)


def test_values_are_stored_as_checked() -> None:
    convention = InputConvention(" 0-255", "BGR", "NHWC")
    assert (convention.value_range, convention.channels, convention.layout) == (
        "0-255",
        "bgr",
        "nhwc",
    )
    x = torch.rand(1, 3, 2, 2)
    assert torch.equal(convention.to_graph(x)[0, 0, 0], x[0, [2, 1, 0], 0, 0] * 255)


def test_metadata_round_trip() -> None:
    convention = InputConvention("0-255", "bgr", "nhwc", mean=(1, 2, 3), std=(4, 5, 6))
    props = convention.metadata()
    assert props[METADATA_KEYS["layout"]] == "nhwc"
    again = InputConvention.from_metadata(props, source="f.onnx")
    assert (again.value_range, again.channels, again.layout) == ("0-255", "bgr", "nhwc")
    assert again.mean == (1.0, 2.0, 3.0) and again.std == (4.0, 5.0, 6.0)
    assert again.sources["mean"] == "file metadata"


def test_bad_recorded_value_names_the_key_and_file() -> None:
    with pytest.raises(ConfigError, match=r"'robustseg.channels' in the metadata of 'f.onnx'"):
        InputConvention.from_metadata({"robustseg.channels": "rbg"}, source="f.onnx")
