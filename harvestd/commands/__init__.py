"""One module per `harvestd` command; each exposes `main(args, config) -> int`."""
