"""OGBench datasets: regeneration with OGBench's oracles (``generate``) and loading (``load``)."""

from laser_train.data.load import (
    DatasetError,
    describe,
    load_task,
    resolve_dataset_path,
    validate_file,
)

__all__ = ['DatasetError', 'describe', 'load_task', 'resolve_dataset_path', 'validate_file']
