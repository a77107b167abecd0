"""HandStudio: learn, fit and inspect a parametric hand model from depth images (Khamis et
al., CVPR 2015). `handstudio.engine` is the numerics (no Qt or VTK), `handstudio.app` the
window and the command line, `handstudio.resources` the template hand and shipped model."""
