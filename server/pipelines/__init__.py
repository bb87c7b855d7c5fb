"""Long work as library functions: scripted demos, segmentation datasets, training, evaluation,
the scan runner and its figures. No argparse here: the CLI and the studio call the same
functions."""
