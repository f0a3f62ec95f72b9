"""armcal: absolute-accuracy calibration of six-axis robot arms."""
__version__ = "0.1.0"
