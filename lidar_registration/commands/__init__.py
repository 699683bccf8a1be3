"""One module per ``lidar-registration`` subcommand (``add_arguments``, ``run``)."""


def stop_flag_on_signals():
    """Install SIGINT/SIGTERM handlers that only raise a flag; returns ``stopped()`` for a
    loop to poll, so long-running commands (play, record) shut down cleanly."""
    import signal

    state = {"stopped": False}

    def _on_signal(_signum: int, _frame: object) -> None:
        state["stopped"] = True

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    return lambda: state["stopped"]
