"""Synthetic data with ground truth: the embedded default aerial survey (and, later, rover scenes)."""

from .aerial import (
    ASPRS_CODES,
    CLASS_NAMES,
    SurveyConfig,
    SyntheticSurvey,
    config_for_points,
    make_survey,
    make_tiles,
    split_survey,
    write_survey,
)

__all__ = ["ASPRS_CODES", "CLASS_NAMES", "SurveyConfig", "SyntheticSurvey", "config_for_points",
           "make_survey", "make_tiles", "split_survey", "write_survey"]
