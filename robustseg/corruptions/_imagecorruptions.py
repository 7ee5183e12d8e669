"""Loading ``imagecorruptions`` 1.1 on current packages (setuptools 81, NumPy 2, scikit-image 0.19).

imagecorruptions 1.1.2 (the last release) breaks in four places on current packages; each
fix below is installed once, only where the failure would happen, and changes no numbers:

- ``import imagecorruptions`` needs ``pkg_resources`` (for its frost images), which
  setuptools 81 removed: when the real module is absent, a minimal module providing
  ``resource_filename`` (through the module's own folder, as pkg_resources resolves it) is
  in ``sys.modules`` during that import only (imagecorruptions keeps the function it
  imported; other code probing for pkg_resources still finds none);
- ``fog`` uses ``np.float_`` (removed in NumPy 2): the package's own ``np`` name is bound to
  a view of NumPy that also has ``float_ = float64`` (NumPy itself is not changed);
- ``glass_blur`` passes ``multichannel=True`` to ``skimage.filters.gaussian`` (removed in
  scikit-image 0.19): the package's ``gaussian`` name is bound to a wrapper translating it
  to ``channel_axis=-1``;
- ``impulse_noise`` calls ``skimage.util.random_noise`` without a seed, which since
  scikit-image 0.19 draws from a fresh unseeded generator: the wrapper seeds it from NumPy's
  global generator, so the result follows ``np.random.seed`` like every other corruption.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import sys
import threading
import types
import warnings
from typing import Any

from robustseg.errors import MissingDependencyError

__all__ = ["INSTALL_HINT", "load"]

INSTALL_HINT = "pip install 'robustseg[corruptions]'"
_LOCK = threading.Lock()
_LOADED: list[types.ModuleType] = []


def _resource_filename(package_or_requirement: str, resource_name: str) -> str:
    """``pkg_resources.resource_filename`` for a module or package name."""
    module = importlib.import_module(package_or_requirement)
    folder = os.path.dirname(module.__file__ or "")
    return os.path.normpath(os.path.join(folder, resource_name))


def _import_with_pkg_resources(name: str) -> types.ModuleType:
    """Import ``name``, with a minimal ``pkg_resources`` during the import if there is none."""
    if "pkg_resources" in sys.modules or importlib.util.find_spec("pkg_resources") is not None:
        return importlib.import_module(name)
    shim = types.ModuleType("pkg_resources")
    shim.__doc__ = "robustseg's minimal stand-in: resource_filename only."
    shim.resource_filename = _resource_filename  # type: ignore[attr-defined]
    sys.modules["pkg_resources"] = shim
    try:
        return importlib.import_module(name)
    finally:
        if sys.modules.get("pkg_resources") is shim:
            del sys.modules["pkg_resources"]


class _NumpyView(types.ModuleType):
    """NumPy as imagecorruptions 1.1 expects it: with the alias ``float_``."""

    def __init__(self, numpy: types.ModuleType) -> None:
        super().__init__("numpy")
        self._numpy = numpy

    def __getattr__(self, name: str) -> Any:
        if name == "float_":
            return self._numpy.float64
        return getattr(self._numpy, name)


class _SkimageView(types.ModuleType):
    """scikit-image whose ``util.random_noise`` draws from NumPy's seeded global generator."""

    def __init__(self, skimage: types.ModuleType, numpy: types.ModuleType) -> None:
        super().__init__("skimage")
        self._skimage = skimage
        self._numpy = numpy
        self.util = types.SimpleNamespace(random_noise=self._random_noise)

    def _random_noise(self, image: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("rng", int(self._numpy.random.randint(0, 2**31 - 1)))
        return self._skimage.util.random_noise(image, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._skimage, name)


def _patch(module: types.ModuleType) -> None:
    numpy = module.np
    if not hasattr(numpy, "float_"):
        module.np = _NumpyView(numpy)  # type: ignore[attr-defined]
    gaussian = module.gaussian
    if "multichannel" not in inspect.signature(gaussian).parameters:

        def compat_gaussian(image: Any, *args: Any, multichannel: bool = False, **kw: Any) -> Any:
            if multichannel:
                kw.setdefault("channel_axis", -1)
            return gaussian(image, *args, **kw)

        module.gaussian = compat_gaussian  # type: ignore[attr-defined]
    import skimage
    import skimage.util

    if "rng" in inspect.signature(skimage.util.random_noise).parameters:
        module.sk = _SkimageView(skimage, numpy)  # type: ignore[attr-defined]


def load() -> types.ModuleType:
    """``imagecorruptions``, imported once with the fixes of the module docs.

    Raises:
        MissingDependencyError: imagecorruptions (or opencv / scikit-image) is not installed.
    """
    with _LOCK:
        if _LOADED:
            return _LOADED[0]
        try:
            with warnings.catch_warnings():  # its `scipy.ndimage.interpolation` import
                warnings.simplefilter("ignore", DeprecationWarning)
                package = _import_with_pkg_resources("imagecorruptions")
        except ImportError as exc:
            raise MissingDependencyError(
                f"The common corruptions need the package imagecorruptions ({exc})",
                hint=INSTALL_HINT,
            ) from None
        _patch(importlib.import_module("imagecorruptions.corruptions"))
        _LOADED.append(package)
        return package
