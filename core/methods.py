"""The four methods as values: what each one's cover keeps, which averaging it runs, what it needs.

Every stage asks the method what to do instead of comparing its name, so a
method is defined here once. A result stores the method by name (`Method.name`);
`METHODS[name]` gives back its value.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    name: str
    label: str  # for the app's settings
    summary: str  # one sentence, for tooltips and help
    rank4: bool = False  # R4: rank-4 averaging over one chain of consecutive triplets (paper §4.1)
    virtual_cameras: bool = False  # VC: a virtual camera per collinear triplet (paper §4.2)
    drops_collinear: bool = False  # GPSFM and GESFM, as the references do: collinear triplets are not averaged
    fundamental_only: bool = False  # averages fundamental matrices even when the images are calibrated
    epipoles_decide: bool = False  # collinear by the epipole ratio alone (the fundamental reference's rule)
    needs_calibration: bool = False  # averages essential matrices only

    def averaging(self, calibrated: bool) -> str:
        """The ADMM setting (`averaging.admm.SETTINGS`) for calibrated (E) or uncalibrated (F) blocks."""
        if self.rank4:
            return "r4e" if calibrated else "r4f"
        return "gesfm" if calibrated else "gpsfm"

    def on_essentials(self, calibrated_input: bool) -> bool:
        """Whether this method averages E (True) or F for input that is, or is not, calibrated."""
        return calibrated_input and not self.fundamental_only


VC = Method("vc", "VC: virtual cameras", "Keeps collinear triplets and gives each one a virtual camera off the line "
            "(paper §4.2), then averages in general position. Linea's method for mixed and forward motion.",
            virtual_cameras=True)
R4 = Method("r4", "R4: rank-4 averaging", "Averages consecutive triplets (i-1, i, i+1) with the rank-4 constraint "
            "of collinear centres (paper §4.1). For image sequences whose centres are all on one line.", rank4=True)
GPSFM = Method("gpsfm", "GPSFM", "Projective averaging of fundamental matrices (rank 6). Drops collinear triplets, "
               "as the reference does; fails when too many are collinear.",
               drops_collinear=True, fundamental_only=True, epipoles_decide=True)
GESFM = Method("gesfm", "GESFM", "Averaging of essential matrices (calibrated only). Drops collinear triplets.",
               drops_collinear=True, needs_calibration=True)

METHODS = {m.name: m for m in (VC, R4, GPSFM, GESFM)}
AUTO = "auto"  # not a method: `solver.choose_method` picks one
CHOICES = (AUTO,) + tuple(METHODS)  # what --method and the app's settings offer
