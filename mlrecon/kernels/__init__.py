"""OpenCL kernel sources (``*.cl``), each with a numpy reference implementation next to its Python wrapper."""
