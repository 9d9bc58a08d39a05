"""Built-in stages. Every module here is imported by :func:`mlrecon.runtime.stage.registry` and registers
its stage classes with :func:`mlrecon.runtime.stage.register_stage`. Keep imports of heavy libraries
(onnxruntime, pyopencl) inside ``setup`` so that listing stages stays fast."""
