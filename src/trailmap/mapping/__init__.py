"""mapping: semantic + geometric costs, ICP registration and the global traversability map.

Modules (imported on use; none is loaded by this package): :mod:`~trailmap.mapping.params`
(the ``mapping:`` config section), :mod:`~trailmap.mapping.fusion` (per-keyframe association,
Cs and Cg kept apart), :mod:`~trailmap.mapping.registration` (odometry-guess point-to-point
ICP), :mod:`~trailmap.mapping.global_map` (voxel map), :mod:`~trailmap.mapping.build` (the
``build-map`` pipeline) and :mod:`~trailmap.mapping.store` (the map folder format).
"""
