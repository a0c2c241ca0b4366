"""Closed-loop evaluation: suites, scoring (DS, RC, IS) and the drive harness."""
