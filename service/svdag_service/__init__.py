"""svdag_service: the builder (voxelize on OpenCL, reduce to the minimal DAG), later the API."""

BUILDER_VERSION = "svdag-builder/1"
