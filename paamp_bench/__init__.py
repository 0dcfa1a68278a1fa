"""paamp-bench: reproduce, check and extend PAAMP (Jaitly & Farzan) as a MILP benchmark.

Pipeline (DESIGN.md section 2):
System -> PolytopeLibrary -> ModeGraph -> Formulation -> Result -> report.
"""

__version__ = "0.1.0"
