# TorchRL CSVLogger: one CSV file a curve under <run_dir>/csv.
backend: csv
