"""The OpenCL kernels (``*.cl``), shipped in the wheel as ``svdag_service.kernels``."""
