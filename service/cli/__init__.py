"""The `deformreg` command.

    main.py          main(argv): register, serve, submit, openapi
    sequence_cli.py  register-sequence, and submit --sequence
    inputs.py        the inputs and outputs a command reads and writes, checked before any work (CliError)
    terminal.py      ProgressLine: the progress line on stderr
    demo.py          the built-in demo problem
"""
