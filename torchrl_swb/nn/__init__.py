"""Neural network parts of the SWB world model (seed appendix D), one concept per file."""
