"""Virtual-patient cohorts: sampled populations stretched by the robot, written as sharded Parquet.

:func:`load_config` reads a cohort description (TOML/JSON, validated), :func:`generate` writes
the dataset (deterministic, resumable, ``local`` or ``ray`` backend), :mod:`torchelbow.cohort.reader`
reads it back for training (:class:`CohortDataset`, :class:`CohortIterableDataset`).
"""

from torchelbow.cohort.config import CohortConfig, default_config_path, load_config, parse_config
from torchelbow.cohort.dataset import DatasetError
from torchelbow.cohort.distributions import CohortConfigError
from torchelbow.cohort.generate import GenerateReport, generate
from torchelbow.cohort.reader import CohortDataset, CohortIterableDataset, read_cohort

__all__ = [
    "CohortConfig",
    "CohortConfigError",
    "CohortDataset",
    "CohortIterableDataset",
    "DatasetError",
    "GenerateReport",
    "default_config_path",
    "generate",
    "load_config",
    "parse_config",
    "read_cohort",
]
