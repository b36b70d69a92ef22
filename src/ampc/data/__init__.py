"""Data sets (Parquet chunks + manifest), states files, and sampling of initial states."""

from ampc.data.dataset import Dataset, labelled_table, read_manifest, schema_for, table_arrays, table_hash
from ampc.data.sampling import REGIONS, sample_initial_states

__all__ = ["REGIONS", "Dataset", "labelled_table", "read_manifest", "sample_initial_states", "schema_for", "table_arrays",
           "table_hash"]
