"""graspd's VCoT-Grasp Python tooling: reference, exporter, checkpoints, training, fixtures.

Modules (imports go one way: common <- runner <- reference <- export; see models/README.md):
common (constants, checkpoint loading, the attention bias, the quantized engine), runner
(TorchScriptRunner: a model package driven as the Rust runtime drives it), reference (the HF
reference query), export (checkpoint -> model package), checkpoint (random checkpoints), train and
train_data, fixtures, dataset, scene, jpeg_cases, int8_ceiling, convert_dataset.
"""
