"""Datasets and shapes: HDF5 store, official pickles, shape files, preprocessing, transforms.

- `h5`: the xpoint HDF5 format (`DatasetWriter`, `write_dataset`, `read_split`, `ShapeDataset`).
- `pickles`: the official 3D-AffordanceNet pickles, read safely (`safe_pickle`).
- `convert`: official pickle -> HDF5.  `info`: `dataset_info(path)`.
- `shapes`: `load_shape(path)` for point-cloud, mesh and `.h5` files.
- `preprocess`: `preprocess(points, num_points)` with the map back to the original points.
- `transforms`: unit-sphere normalisation, the paper's augmentations, the No Label rule.
- `synth`: the procedural synthetic affordance benchmark (`generate_shape`, `write_benchmark`).
"""

from xpoint.data.convert import convert
from xpoint.data.h5 import (
    FORMAT,
    FORMAT_VERSION,
    DatasetWriter,
    ShapeDataset,
    read_split,
    write_dataset,
)
from xpoint.data.info import dataset_info
from xpoint.data.pickles import (
    read_records,
    read_samples,
    write_full_shape_pickle,
    write_partial_pickle,
    write_rotate_pickle,
)
from xpoint.data.preprocess import Preprocessed, farthest_point_indices, preprocess
from xpoint.data.shapes import LoadedShape, load_shape
from xpoint.data.synth import (
    CATEGORIES,
    SynthShape,
    generate_shape,
    generate_split,
    write_benchmark,
)
from xpoint.data.transforms import (
    Augmentation,
    multiclass_targets,
    normalize_unit_sphere,
    random_jitter,
    random_rotation,
    random_shuffle,
    rotation_about_up,
)

__all__ = [
    "CATEGORIES",
    "SynthShape",
    "generate_shape",
    "generate_split",
    "write_benchmark",
    "FORMAT",
    "FORMAT_VERSION",
    "Augmentation",
    "DatasetWriter",
    "LoadedShape",
    "Preprocessed",
    "ShapeDataset",
    "convert",
    "dataset_info",
    "farthest_point_indices",
    "load_shape",
    "multiclass_targets",
    "normalize_unit_sphere",
    "preprocess",
    "random_jitter",
    "random_rotation",
    "random_shuffle",
    "read_records",
    "read_samples",
    "read_split",
    "rotation_about_up",
    "write_dataset",
    "write_full_shape_pickle",
    "write_partial_pickle",
    "write_rotate_pickle",
]
