"""One module per ``lidar-registration`` subcommand (``add_arguments``, ``run``)."""
