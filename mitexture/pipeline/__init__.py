"""Optimisation loops (fit, and later transfer) and the result folder they write."""
