"""The digital twin: mill models (NARX, ARX), regulatory model and the closed-loop forecaster."""
