"""Geometric identification by Levenberg-Marquardt: the identification problem (analytic Jacobian per parameter group), identifiability, outliers, standard deviations."""
