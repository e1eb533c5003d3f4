"""vmao_model: the V-MAO contact model (CVAE), the Top-1 baseline, training and evaluation."""

from .cvae import ContactCVAE, ContactOutput, LossTerms, ModelConfig, Top1Baseline, contact_loss
from .labels import contact_labels, contact_labels_batch
from .sampling import best_distinct_pairs, sample_contact_tuples

__all__ = [
    "ContactCVAE",
    "ContactOutput",
    "LossTerms",
    "ModelConfig",
    "Top1Baseline",
    "best_distinct_pairs",
    "contact_labels",
    "contact_labels_batch",
    "contact_loss",
    "sample_contact_tuples",
]
