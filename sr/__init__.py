"""Super-resolution (TTSR, TTSR-FD, TTSR-DMK): to come (issue 7)."""
