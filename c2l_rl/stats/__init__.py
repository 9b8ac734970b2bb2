"""Stage I statistics: finding a valid instrument lag with the AB criterion.

* :mod:`~c2l_rl.stats.ab_criterion`: :func:`find_valid_iv`, the search over lags;
* :mod:`~c2l_rl.stats.results`: its result types (:class:`IVSearchResult`, :class:`LagTest`, :class:`TestOutcome`);
* :mod:`~c2l_rl.stats.nonlinear_iv`: the cross-fitted nonlinear IV regression ``l`` (:class:`CrossFittedIV`);
* :mod:`~c2l_rl.stats.iv_regression`: two-stage least squares (:class:`LinearIVRegression`, with its lagged fit);
* :mod:`~c2l_rl.stats.instrument_strength`: how strong an instrument is (canonical correlations, Cragg–Donald);
* :mod:`~c2l_rl.stats.moment_test`: the over-identification moment tests;
* :mod:`~c2l_rl.stats.block_null`: nulls for serially dependent pairs (block Wald, block HSIC);
* :mod:`~c2l_rl.stats.hsic`: HSIC independence tests;
* :mod:`~c2l_rl.stats.kernels`: Gaussian kernels, widths and feature maps.
"""
