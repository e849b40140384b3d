"""One module per op family; each registers its golden cases with cmfiou_ref.golden.registry.register."""
