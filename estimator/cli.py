"""The ``estimator`` command line tool: one command, one subcommand per offline job.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int`` (the exit code) and a module docstring whose first line is the help text.
"""

import argparse
import importlib
import importlib.util
import sys

# Subcommand name -> module. Modules are imported only when present.
SUBCOMMANDS = {
    'simulate': 'estimator.simulate',
    'replay': 'estimator.replay',
    'compare': 'estimator.compare',
    'tune': 'estimator.tune',
    'evaluate': 'estimator.evaluate',
}


def build_parser():
    """Return the argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(
        prog='estimator',
        description='Offline tools of the attitude estimator: simulate scenarios, replay '
                    'rosbag2 bags through the filter, compare settings, evaluate settings on '
                    'many bags, tune noise.')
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
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print('estimator: interrupted', file=sys.stderr)
        return 130
    except OSError as err:  # e.g. a full disk while writing the output: one line, exit 2
        print(f'estimator {args.command}: error: {" ".join(str(err).split())}',
              file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
