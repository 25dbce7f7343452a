"""Classical stereo matchers: references for the networks and disparities for adaptation.

=================  ==================================================================
``sgbm``           OpenCV StereoSGBM (``sgbm_disparity``), the classical reference
``ad_census``      AD-Census with a left-right consistency confidence
                   (``ad_census_disparity`` -> (disparity, confidence)), the matcher
                   whose output Tonioni et al. (ICCV 2017) adapt a network to
``predictor``      both as batch predictors of ``zole.evaluation.evaluate``
                   (``baseline_predictor(name, **options)``)
=================  ==================================================================
"""
from .ad_census import ad_census_disparity, left_right_consistency
from .fill import fill_background
from .predictor import BASELINES, baseline_predictor, pairwise_predictor, to_bgr_uint8
from .sgbm import FILL_MODES, SGBM_MODES, sgbm_disparity

__all__ = ["BASELINES", "FILL_MODES", "SGBM_MODES", "ad_census_disparity", "baseline_predictor",
           "fill_background", "left_right_consistency", "pairwise_predictor", "sgbm_disparity",
           "to_bgr_uint8"]
