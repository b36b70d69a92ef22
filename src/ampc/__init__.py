"""ampc: approximate MPC by imitation learning.

The pipeline, one way: plant -> teacher (MPC) -> data set -> learner -> policy -> evaluation ->
report and export.
"""

__version__ = "0.1.0"
