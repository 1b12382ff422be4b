"""mapping: semantic + geometric costs, ICP registration and the global traversability map.

Modules (imported on use; none is loaded by this package): :mod:`~trailmap.mapping.params`
(the ``mapping:`` config section), :mod:`~trailmap.mapping.fusion` (keyframe pairing and
per-keyframe association, Cs and Cg kept apart), :mod:`~trailmap.mapping.registration`
(the stateful odometry-guess registration stage and its warnings), :mod:`~trailmap.mapping.icp`
(its ICP estimators) and :mod:`~trailmap.mapping.global_map` (voxel map). The ``build-map``
command that runs them lives in :mod:`trailmap.pipeline`; the map folder format in
:mod:`trailmap.io.mapfile`.
"""
