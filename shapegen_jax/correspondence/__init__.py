"""Correspondence between shapes of a category: baselines with the warp's signature and
the benchmark behind experiments/eval_correspondence.py."""

from shapegen_jax.correspondence.baselines import (BASELINES, CorrespondenceMethod, CPDConfig,
                                                   FPFHConfig, PreparedShape, cpd, fpfh_nn,
                                                   library_refiner, nonrigid_cpd, prepare,
                                                   sdf_refiner, uniform_scaling)

__all__ = [
    "BASELINES", "CPDConfig", "CorrespondenceMethod", "FPFHConfig", "PreparedShape", "cpd",
    "fpfh_nn", "library_refiner", "nonrigid_cpd", "prepare", "sdf_refiner",
    "uniform_scaling",
]
