import signal
import sys

try:
    from .cli import main
except KeyboardInterrupt:  # Ctrl-C while the command line is still being imported
    sys.stderr.write("testbed: interrupted\n")
    sys.exit(128 + signal.SIGINT)

sys.exit(main())
