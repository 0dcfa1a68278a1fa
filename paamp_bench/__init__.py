"""paamp-bench: reproduce, check and extend PAAMP (Jaitly & Farzan) as a MILP benchmark.

Pipeline:
System -> PolytopeLibrary -> ModeGraph -> Formulation -> Result -> report.
"""

__version__ = "0.1.0"
