"""Procedurally rendered data: the ``synthetic-indoor`` dataset and its numpy ray caster.

:class:`SyntheticIndoor` (registered as ``synthetic-indoor``) renders indoor corridors and
rooms with free-space masks from a seed, with no download. The private modules hold the
renderer: ``_raycast`` (rays, planes and boxes), ``_indoor_layout`` (sampling a scene),
``_indoor_scene`` (rendering and shading), ``_indoor_objects`` (obstacles and people) and
``_indoor_materials`` (textures).
"""

from robustseg.datasets.synthetic.indoor import SceneInfo, SyntheticIndoor

__all__ = ["SceneInfo", "SyntheticIndoor"]
