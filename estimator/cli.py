"""The ``estimator`` command line tool: one command, one subcommand per offline job.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int`` (the exit code) and a module docstring whose first line is the help text.
SIGINT and SIGTERM stop a subcommand the same way (``estimator.interrupt``): its outputs are
complete or absent, and the exit code is 130 after SIGINT, 143 after SIGTERM.
"""

import argparse
import importlib
import importlib.util
import sys

from estimator import interrupt

# Subcommand name -> module. Modules are imported only when present.
SUBCOMMANDS = {
    'simulate': 'estimator.simulate',
    'replay': 'estimator.replay',
    'compare': 'estimator.compare',
    'tune': 'estimator.tune',
}


def build_parser():
    """Return the argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog='estimator',
        description='Offline tools of the attitude estimator: simulate scenarios, replay '
                    'rosbag2 bags through the filter, compare settings, tune noise.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name, module_name in SUBCOMMANDS.items():
        if importlib.util.find_spec(module_name) is None:
            continue
        module = importlib.import_module(module_name)
        summary = (module.__doc__ or name).strip().splitlines()[0]
        p = sub.add_parser(name, help=summary, description=module.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv=None):
    """Run the ``estimator`` command; return its exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, '_run', None):
        parser.print_help()
        return 2
    previous = interrupt.handle_sigterm()  # for this command only (main may be called in-process)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt as exc:  # SIGINT, or SIGTERM (interrupt.Terminated)
        code = interrupt.exit_code(exc)
        name = 'SIGTERM' if code == interrupt.EXIT_SIGTERM else 'SIGINT'
        print(f'estimator {args.command}: interrupted ({name}); no partial output left',
              file=sys.stderr)
        return code
    except OSError as err:  # e.g. a full disk while writing the output: one line, exit 2
        print(f'estimator {args.command}: error: {" ".join(str(err).split())}',
              file=sys.stderr)
        return 2
    finally:
        interrupt.restore_sigterm(previous)


if __name__ == '__main__':
    sys.exit(main())
