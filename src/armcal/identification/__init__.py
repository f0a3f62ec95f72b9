"""Geometric identification by Levenberg–Marquardt.

* :mod:`.problem` — the identification problem: parameter layout, residuals, analytic Jacobian;
* :mod:`.lm` — the Levenberg–Marquardt loop;
* :mod:`.start` — closed-form starting frames;
* :mod:`.consistency` — the check before any fit that the data fit the robot, base and tool left free;
* :mod:`.identify` — :func:`identify`, its options, identifiability, outliers and the report.

Note: importing this package binds ``armcal.identification.identify`` to the *function*
(the public name wins); the module stays importable by its full name, so
``from armcal.identification.identify import identify, IdentificationOptions`` works as before.
"""

from armcal.identification.identify import IdentificationOptions, IdentificationResult, ParameterInfo, Status, identify, initial_frames

__all__ = ["IdentificationOptions", "IdentificationResult", "ParameterInfo", "Status", "identify", "initial_frames"]
