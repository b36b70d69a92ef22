"""Data sets (Parquet chunks + manifest), states files, and sampling of initial states."""

from ampc.data.dataset import Dataset, RowGroup, check_parameters, read_manifest
from ampc.data.hashing import table_hash
from ampc.data.schema import labelled_table, schema_for, table_arrays, table_parameter_arrays
from ampc.data.sampling import REGIONS, parameter_rng, sample_initial_states, sample_parameters

__all__ = ["REGIONS", "Dataset", "RowGroup", "check_parameters", "labelled_table", "parameter_rng", "read_manifest",
           "sample_initial_states", "sample_parameters", "schema_for", "table_arrays", "table_hash",
           "table_parameter_arrays"]
