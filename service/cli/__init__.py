"""The `deformreg` command.

    main.py          main(argv): register, serve, submit, openapi
    sequence_cli.py  register-sequence, and submit --sequence
    terminal.py      ProgressLine: the progress line on stderr
    demo.py          the built-in demo problem
"""
