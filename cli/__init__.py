"""The `karnet` command line (installed as the package karnet_cli): thin over the libraries."""
