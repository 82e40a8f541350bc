"""Evaluation library: corpus BLEU-1..4, METEOR, ROUGE-L, CIDEr, SPICE with pycocoevalcap 1.2.

Entry points: ``Scorer`` (context manager; one METEOR process per run), ``score_corpus``,
and the table helpers. See ``scorer.py`` for the bad-input policy.
"""
from pipeline.evaluation.scoring import bootstrap
from pipeline.evaluation.scoring._java import ScoringError
from pipeline.evaluation.scoring.scorer import (BLEU, METRICS, SCORES_COLUMNS, MetricScore, Scorer, Scores,
                     score_corpus)
from pipeline.evaluation.scoring.spice import CORENLP_JARS, CORENLP_URL, corenlp_search_dirs, locate_corenlp
from pipeline.evaluation.scoring.tables import hypotheses_from_generations, references_from_instructions, scores_frame
from pipeline.evaluation.scoring.tokenizers import TOKENIZERS, ptb_tokenize, r2r_join, tokenize_texts

__all__ = [
    "bootstrap", "BLEU", "METRICS", "SCORES_COLUMNS", "TOKENIZERS", "CORENLP_JARS", "CORENLP_URL",
    "MetricScore", "Scorer", "Scores", "ScoringError", "score_corpus",
    "corenlp_search_dirs", "locate_corenlp",
    "hypotheses_from_generations", "references_from_instructions", "scores_frame",
    "ptb_tokenize", "r2r_join", "tokenize_texts",
]
