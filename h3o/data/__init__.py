"""Datasets: the prepared-dataset format, its reader, the synthetic benchmark and real-data converters."""
