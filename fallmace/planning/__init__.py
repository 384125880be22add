"""Layer 2: the DP grid-search planner of Ha & Liu (2015): value tables, plans, DP experience."""
