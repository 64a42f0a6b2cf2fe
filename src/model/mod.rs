//! Stage 2: VCoT-Grasp inference (detect → zoom-in crop → grasp) on libtorch.
