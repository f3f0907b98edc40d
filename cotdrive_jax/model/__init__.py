"""CoT-Drive forecaster in Flax NNX (docs/design.md section 4): see forecaster.py."""

from cotdrive_jax.model.config import (
           ENSEMBLES,
           model_config,
           num_members,
           num_modes,
           parse_ensemble,
)
from cotdrive_jax.model.forecaster import Forecaster
from cotdrive_jax.model.language import text_inputs, with_text

__all__ = ["ENSEMBLES", "Forecaster", "model_config", "num_members", "num_modes",
           "parse_ensemble", "text_inputs", "with_text"]
