"""The system side of XCP: the A2L description generated from a slave's memory map
(:mod:`ionspark.xcp.a2l`)."""
