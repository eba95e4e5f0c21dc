"""The builder: a mesh (or an ooc_svo_builder octree) in, the minimal sparse voxel DAG out.

- :mod:`.mesh`: loading triangle meshes (OBJ, PLY, STL, OFF, GLB, glTF) with trimesh.
- the cube of voxels a build fills: :class:`svdag.grid.Grid` (the client's, one for both).
- :mod:`.voxelize`: conservative triangle/box voxelization on OpenCL, brick by brick.
- :mod:`.nodetable`, :mod:`.reduce`: bottom-up reduction into per-level hash tables.
- :mod:`.morton`: Morton codes of bricks and voxels.
- :mod:`.octree`: ooc_svo_builder input.
- :mod:`.pipeline`: the whole build, with its statistics and progress.

May import: :mod:`svdag_opencl`, :mod:`svdag_service.settings`, :mod:`svdag_service.fileio`
and :mod:`svdag` (and ``svdag_service.BUILDER_VERSION``); never jobs, storage, access,
tracer, operations, metrics, worker, api or cli.
"""
