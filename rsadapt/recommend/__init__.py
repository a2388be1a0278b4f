"""Choosing without ground truth: rank zoo models by label-free scores on a user's unlabelled target
(:func:`recommend_models`), and candidate training sets by their domain distance to it
(:func:`recommend_training_sets`). See :mod:`rsadapt.recommend.scores` and :mod:`rsadapt.recommend.profile`."""
from .core import Recommendation, recommend_models, recommend_training_sets
from .profile import GROUPS, DomainProfile, domain_distance, group_distance, profile_dataset
from .ranking import pairwise_agreement, ranks, spearman
from .scores import SCORE_KEYS, combine, model_scores, pair_scores

__all__ = ["recommend_models", "recommend_training_sets", "Recommendation", "profile_dataset", "DomainProfile",
           "domain_distance", "group_distance", "GROUPS", "model_scores", "pair_scores", "combine", "SCORE_KEYS",
           "spearman", "pairwise_agreement", "ranks"]
