"""An externally measured mounting attitude of the star sensor (e.g. theodolite on the
alignment cube), a prior of the camera-model fit.

The principal point and the misalignment image almost alike (a pp shift of d px and a turn of
d pitch / f), so the split between them is weakly determined by the star data (docs/results.md).
The prior enters the fit (`camera_fit.fit_camera_model`) as three rows ``(m - m_prior) / sigma``
and separates them; the polynomial and Zernike models then keep their tilt-like quadratic fields
(a tilted detector's keystone), which without the prior belong to the misalignment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from station.errors import AnalysisError

ARCSEC_DEG = 1.0 / 3600.0


@dataclass(frozen=True)
class MountingPrior:
    """Externally measured mounting attitude: (u, v, w) deg in the misalignment convention of the
    camera models, with a standard uncertainty `sigma_arcsec` per angle."""

    attitude_deg: tuple[float, float, float]
    sigma_arcsec: float

    def __post_init__(self) -> None:
        if len(self.attitude_deg) != 3 or not np.all(np.isfinite(self.attitude_deg)):
            raise AnalysisError(
                f"mounting prior: the attitude needs 3 finite angles (u, v, w deg); "
                f"got {self.attitude_deg}."
            )
        if not (self.sigma_arcsec > 0 and np.isfinite(self.sigma_arcsec)):
            raise AnalysisError(
                f"mounting prior: the uncertainty must be > 0 arcsec; got {self.sigma_arcsec}."
            )

    @classmethod
    def parse(cls, text: str) -> MountingPrior:
        """From ``"u,v,w;sigma_arcsec"`` (deg; arcsec), the form of ``-p mounting_prior=...``.

        Parameters
        ----------
        text : str
            ``"u,v,w;sigma_arcsec"``: attitude angles in deg, their standard uncertainty in arcsec.

        Returns
        -------
        MountingPrior
            The prior.

        Raises
        ------
        AnalysisError
            The text is not of that form (the message shows it).
        """
        try:
            angles, sigma = text.split(";")
            u, v, w = (float(a) for a in angles.split(","))
            return cls((u, v, w), float(sigma))
        except ValueError:
            raise AnalysisError(
                f"mounting_prior {text!r}: write it as u,v,w;sigma_arcsec (deg; arcsec), "
                "e.g. -p mounting_prior='0.05,-0.03,0.2;5'."
            ) from None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form.

        Returns
        -------
        dict
            ``attitude_deg`` (list of 3, deg) and ``sigma_arcsec`` (arcsec).
        """
        return {"attitude_deg": list(self.attitude_deg), "sigma_arcsec": self.sigma_arcsec}
