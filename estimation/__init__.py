"""The science of microbrdf as pure functions on arrays (no Qt, no devices, no files but CSV).

Cross-section geometry, exact visibility, the forward model (visible measure V, its parts of the
paper's eq. 8, the flatland BRDF, Fresnel), and the estimator.

Importing it changes nothing process-wide: the entry points pin BLAS to one thread
(:func:`common.blas.pin_blas`).
"""
