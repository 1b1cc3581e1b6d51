"""mhdp: active perception on top of the Multimodal Hierarchical Dirichlet Process."""

__version__ = "0.1.0"
