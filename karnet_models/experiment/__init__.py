"""The experiment layer: what `karnet reproduce` and `karnet eval-drive` run, above both libraries.

It may import everything in karnet_data (a recipe's dataset is built here, `recipes`) and in
karnet_models (the models trained and scored here, `reproduce`, `drive_table`), and drives highway-env
in closed loop (`closed_loop`); the rest of karnet_models never imports ingest. The CLI above it only
parses options, draws progress and prints.
"""
