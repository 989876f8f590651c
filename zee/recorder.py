"""``python -m zee.recorder record ...``: the recorder's process by the path `zee up`, compose.yaml and the docs
start it with (the same as ``zee record``). The recorder itself is :mod:`zee.log.recorder`."""

from zee.log.record import exit_now, main

if __name__ == "__main__":
    exit_now(main())
