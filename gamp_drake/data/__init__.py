"""Demonstrations: the type, its on-disk format, validation and loaders."""

from .chunks import Chunks, sample_chunks
from .demonstrations import (FORMAT_VERSION, Demonstrations, DemonstrationsError, atomic_write,
                             validate)
from .executions import ExecutionRecord, as_execution_records, executions_to_demonstrations
from .moving_object import build_moving_object_dataset
from .painting import build_painting_dataset
from .planar import letters_in_plane
from .loaders import (DATA_DIR_ENV, LASA_SCALE, LETTERS_DT, LETTERS_SCALE, default_data_dir,
                      lasa_names, load_lasa, load_letter_file, load_letters)

__all__ = ["ExecutionRecord", "as_execution_records", "executions_to_demonstrations", "build_moving_object_dataset", "build_painting_dataset", "letters_in_plane", "Chunks", "sample_chunks", "FORMAT_VERSION", "Demonstrations", "DemonstrationsError", "atomic_write", "validate",
           "DATA_DIR_ENV", "LASA_SCALE", "LETTERS_DT", "LETTERS_SCALE", "default_data_dir",
           "lasa_names", "load_lasa", "load_letter_file", "load_letters"]
