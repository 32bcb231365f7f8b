"""rmfc-codegen: the robust multilayer fuzzy model-following controller (RMFC) of Tsai, Wang
and Lin, built in CasADi from a derived arm model, compiled, simulated and exported as C."""

__version__ = "0.1.0"
