"""rerun recording shared by both processes: ids, flags, styling, blueprint, columnar loggers."""
