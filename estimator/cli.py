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

from estimator import interrupt, malloc

# Subcommand name -> module. Modules are imported only when present.
SUBCOMMANDS = {
    'simulate': 'estimator.simulate',
    'replay': 'estimator.replay',
    'compare': 'estimator.compare',
    'tune': 'estimator.tune',
    'evaluate': 'estimator.evaluate',
    'calibrate-mag': 'estimator.calibrate_mag',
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
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:  # a missing library: the others still work
            why = missing_dependency(err)
            p = sub.add_parser(name, help=f'(unavailable: {why})', add_help=False)
            p.add_argument('rest', nargs=argparse.REMAINDER)
            p.set_defaults(_run=lambda args, why=why: _unavailable(args, why))
            continue
        summary = (module.__doc__ or name).strip().splitlines()[0]
        p = sub.add_parser(name, help=summary, description=module.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


# Python libraries of the offline tools: how to install each (rosdep key; pip name).
INSTALL_HINTS = {
    'rosbags': 'rosdep key python3-rosbags-pip, or pip install rosbags',
    'matplotlib': 'rosdep key python3-matplotlib, or pip install matplotlib',
    'tqdm': 'rosdep key python3-tqdm, or pip install tqdm',
    'numpy': 'rosdep key python3-numpy, or pip install numpy',
    'yaml': 'rosdep key python3-yaml, or pip install PyYAML',
}


def missing_dependency(err):
    """Return a one-line text naming the library an ``ImportError`` misses and its install.

    :param err: the ``ImportError`` (``ModuleNotFoundError``) raised by an import.
    """
    module = (getattr(err, 'name', None) or '').split('.')[0]
    if not module:
        return ' '.join(str(err).split())
    hint = INSTALL_HINTS.get(module)
    return f'needs the Python package {module}' + (f' ({hint})' if hint else '')


def _unavailable(args, why):
    print(f'estimator {args.command}: error: this command {why}', file=sys.stderr)
    return 2


def main(argv=None):
    """Run the ``estimator`` command; return its exit code.

    :param argv: the arguments (None: ``sys.argv``, and this process is the command: it
        keeps freed memory for its next use, ``malloc.keep_freed_memory``).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, '_run', None):
        parser.print_help()
        return 2
    if argv is None:  # this process is the command: its arrays' pages are reused, not faulted
        malloc.keep_freed_memory()  # (callers with argv, e.g. tests, keep their own malloc)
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
