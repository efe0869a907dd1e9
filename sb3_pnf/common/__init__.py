"""
Layer L0, imported by every other layer and importing none of them: exception types (``errors``), atomic writes and
checksums (``io``), interrupts that wait for a write to finish (``interrupts``), the ensemble linear layer
(``layers``), RNG states (``rng``), statistics (``stats``), safe YAML (``yaml_safe``), learning-rate schedules
(``schedules``) and the file format of model zips and checkpoints (``checkpoint``).
"""
