"""What an evaluation shows: Table 1 (both protocols) and the figures."""
