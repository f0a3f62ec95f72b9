"""Names of the calibration methods and skeleton priors (kept light: the CLI parser imports it)."""

GEOMETRIC_METHODS = ("nominal", "frames", "lm")
NETWORK_METHODS = ("hybrid", "coupled", "dnn")
GP_METHODS = ("gp",)  # the LM skeleton plus a Gaussian-process residual model (armcal.learning.gp)
METHODS = GEOMETRIC_METHODS + NETWORK_METHODS + GP_METHODS
PRIORS = ("lm", "frames", "nominal")
