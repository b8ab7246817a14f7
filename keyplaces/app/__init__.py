"""The application: the command line, the run pipeline over a sequence and its results folder,
benchmarks, the report, figures and the live view."""
