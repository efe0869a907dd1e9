"""``python -m sb3_pnf.zoo {train,enjoy,record_video} ARGS`` (see :func:`sb3_pnf.zoo.cli.main`)."""

from sb3_pnf.zoo.cli import main

if __name__ == "__main__":
    main()
