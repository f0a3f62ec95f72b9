"""Names of the calibration methods and skeleton priors (kept light: the CLI parser imports it)."""

GEOMETRIC_METHODS = ("nominal", "frames", "lm")
NETWORK_METHODS = ("hybrid", "coupled", "dnn")
METHODS = GEOMETRIC_METHODS + NETWORK_METHODS
PRIORS = ("lm", "frames", "nominal")
