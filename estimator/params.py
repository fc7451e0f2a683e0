"""ROS 2 parameter files (``--params-file``) and ``name:=value`` overrides, without ROS.

A parameter file has the layout ``ros2 run ... --ros-args --params-file`` reads::

    /**:                      # or /**/attitude_estimator, /auv/attitude_estimator, ...
      ros__parameters:
        gyro_noise: 1.0e-3

Values are typed the way ``--ros-args -p name:=value`` types them: YAML scalars, so ``true`` is a
bool, ``1`` an int, ``1.0`` and ``1e-3`` floats and anything else a string. Node keys match as
rcl matches them (``/**``, ``/**/name``, ``/ns/name``, ``name``, ``*`` for one namespace token);
the matching entries apply in file order, later ones winning; ``-p`` overrides apply last. A
file of which no entry applies to the node is an error naming its keys. The output of ``ros2
param dump`` loads as it is: the standard parameters of every node (``use_sim_time``,
``start_type_description_service``, ``qos_overrides.*``) are accepted and ignored.
Nested mappings below ``ros__parameters`` become dotted names (``a: {b: 1}`` is ``a.b``), as ROS
does; none of ours are nested, so they are reported as unknown.

Run ``python -m estimator.params > config/estimator.yaml`` to regenerate the default file.
"""

from dataclasses import MISSING
import difflib
from pathlib import Path
import re
import sys
import textwrap

import yaml

from estimator.settings import parameter_fields, settings_from_parameters

DEFAULT_NODE_NAME = 'attitude_estimator'

# YAML 1.1 (PyYAML) reads 1e-3 as a string; ROS (rcl_yaml_param_parser, strtod) reads a double.
_FLOAT_RE = re.compile(
    r'^[-+]?(?:[0-9][0-9_]*\.[0-9_]*(?:[eE][-+]?[0-9]+)?|\.[0-9_]+(?:[eE][-+]?[0-9]+)?'
    r'|[0-9][0-9_]*[eE][-+]?[0-9]+|\.(?:inf|Inf|INF)|[-+]\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$')


class _RosLoader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` (no dot) as a float, like ROS does."""


_RosLoader.yaml_implicit_resolvers = {
    k: [(tag, regexp) for tag, regexp in v if tag != 'tag:yaml.org,2002:float']
    for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
_RosLoader.add_implicit_resolver('tag:yaml.org,2002:float', _FLOAT_RE,
                                 list('-+0123456789.'))


def parse_value(text):
    """Return the typed value of a ``-p name:=value`` string, as ROS types it.

    :param text: the value as written on the command line.
    :returns: bool, int, float, str or a list of them.
    :raises ValueError: when the text is not a single YAML value (e.g. a mapping).
    """
    if text.strip() == '':
        return ''
    try:
        value = yaml.load(text, Loader=_RosLoader)
    except yaml.YAMLError:
        return text
    if value is None:
        return text
    if isinstance(value, dict):
        raise ValueError(f'parameter value {text!r} is a mapping; give a single value')
    return value


def parse_override(text):
    """Split one ``name:=value`` override into ``(name, typed value)``.

    :param text: e.g. ``'use_mag:=false'``.
    :raises ValueError: when ``:=`` is missing or the name is empty.
    """
    if ':=' not in text:
        raise ValueError(f'parameter override {text!r} must have the form NAME:=VALUE')
    name, _, value = text.partition(':=')
    name = name.strip()
    if not name:
        raise ValueError(f'parameter override {text!r} has an empty name')
    return name, parse_value(value)


def _flatten(mapping, prefix=''):
    """Return nested parameter mappings as ``{dotted.name: value}``."""
    out = {}
    for key, value in mapping.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(_flatten(value, name + '.'))
        else:
            out[name] = value
    return out


# Parameters every rclpy node has (``ros2 param dump`` writes them): accepted in a file or as an
# override, and ignored by the offline tools.
STANDARD_PARAMETERS = frozenset({'use_sim_time', 'start_type_description_service'})
STANDARD_PREFIXES = ('qos_overrides.',)
_TOKEN_RE = re.compile(r'[A-Za-z0-9_]+\Z')


def is_standard_parameter(name):
    """Return True for a parameter every rclpy node has (``use_sim_time``, ``qos_overrides.*``).

    :param name: the dotted parameter name.
    """
    return name in STANDARD_PARAMETERS or name.startswith(STANDARD_PREFIXES)


def fully_qualified_name(node_name=DEFAULT_NODE_NAME, namespace='/'):
    """Return a node's fully qualified name, ``/ns/name``.

    :param node_name: the node's name, without namespace.
    :param namespace: the node's namespace (``/`` or ``/a/b``; a missing leading slash is
        added).
    :raises ValueError: when the name is empty or contains a slash.
    """
    node_name = str(node_name)
    if not node_name or '/' in node_name:
        raise ValueError(f'node name {node_name!r} must be a non-empty name without "/"')
    ns = '/' + str(namespace).strip('/')
    return (ns.rstrip('/') + '/' + node_name) if ns != '/' else '/' + node_name


def node_key_pattern(key):
    """Return the regular expression of a parameter file's node key, as rcl reads it.

    A key without a leading slash gets one (``name`` is ``/name``); ``/**`` stands for any
    number of namespace tokens (none included) and ``/*`` for exactly one token, so ``/**``
    matches every node, ``/**/name`` a node ``name`` in any namespace and ``/ns/*`` every node
    of ``/ns``.

    :param key: the node key, e.g. ``/**``, ``/**/attitude_estimator``, ``/auv/*``.
    """
    key = str(key)
    if not key.startswith('/'):
        key = '/' + key
    bad = [t for t in key[1:].split('/') if t not in ('*', '**') and not _TOKEN_RE.match(t)]
    if bad:
        raise ValueError(f'node key {key!r}: each part must be a name of letters, digits and '
                         "'_', or a whole wildcard * or ** (not " + repr(bad[0]) + ')')
    out = []
    i = 0
    while i < len(key):
        if key.startswith('/**', i):
            out.append(r'(?:/[^/]+)*')
            i += 3
        elif key.startswith('/*', i):
            out.append(r'/[^/]+')
            i += 2
        else:
            out.append(re.escape(key[i]))
            i += 1
    return re.compile(''.join(out) + r'\Z')


def _read_params_doc(path):
    """Return the mapping of node keys of a parameter file (empty for an empty file)."""
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as e:
        raise ValueError(f'cannot read parameter file {str(path)!r}: {e.strerror}') from None
    try:
        doc = yaml.load(text, Loader=_RosLoader)
    except yaml.YAMLError as e:
        detail = str(e).splitlines()[0] if str(e) else 'invalid YAML'
        raise ValueError(f'parameter file {str(path)!r} is not valid YAML: {detail}') from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ValueError(f'parameter file {str(path)!r} must be a mapping of node names to '
                         '{ros__parameters: {...}}')
    entries = {}
    for key, entry in doc.items():
        if not isinstance(entry, dict) or 'ros__parameters' not in entry:
            raise ValueError(f'parameter file {str(path)!r}: entry {key!r} must contain '
                             'ros__parameters')
        values = entry['ros__parameters'] or {}
        if not isinstance(values, dict):
            raise ValueError(f'parameter file {str(path)!r}: {key}.ros__parameters must be a '
                             'mapping of parameter names to values')
        entries[str(key)] = _flatten(values)
    return entries


def _entries_for_node(files, fqn):
    """Return ``{name: value}`` of the entries of parameter files that apply to node ``fqn``.

    As rcl does: the files are merged into one list of node keys (a key keeps the place of
    its first appearance; a later file's values for it replace the earlier ones), and the
    matching entries are applied in that order, later ones winning.

    :raises ValueError: when a non-empty file has no entry for the node, naming its keys.
    """
    merged = {}
    for path in files:
        entries = _read_params_doc(path)
        if entries and not any(node_key_pattern(k).match(fqn) for k in entries):
            raise ValueError(
                f'parameter file {str(path)!r} has no entry for node {fqn} (its keys: '
                f'{", ".join(entries)}); use a key such as /** or /**/{fqn.rsplit("/", 1)[1]}, '
                'or give the node name and namespace the file is for (--node-name, '
                '--namespace)')
        for key, values in entries.items():
            merged.setdefault(key, {}).update(values)
    params = {}
    for key, values in merged.items():
        if node_key_pattern(key).match(fqn):
            params.update(values)
    return params


def load_params_file(path, node_name=DEFAULT_NODE_NAME, namespace='/'):
    """Return ``{name: value}`` of the entries of a ROS 2 parameter file that apply to the node.

    Node keys are matched as rcl matches them (``node_key_pattern``): ``/**``, ``/**/name``,
    ``/ns/name``, ``name``, ``/ns/*``; matching entries apply in file order, later ones win.
    Standard parameters (``use_sim_time``, ``qos_overrides.*``: ``ros2 param dump`` writes
    them) are returned too; ``merge_parameters`` drops them.

    :param path: the YAML file.
    :param node_name: the node's name.
    :param namespace: the node's namespace.
    :raises ValueError: when the file is missing, is not valid YAML, has the wrong layout or
        has entries of which none applies to the node.
    """
    return _entries_for_node([path], fully_qualified_name(node_name, namespace))


def _check_known(params):
    """Raise ValueError naming unknown parameters, with the closest known name."""
    known = [f.name for f in parameter_fields()]
    for name in params:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f'; did you mean {close[0]!r}?' if close else ''
            raise ValueError(f'unknown parameter {name!r}{hint} (known: {", ".join(known)})')


def merge_parameters(params_files=(), overrides=(), node_name=DEFAULT_NODE_NAME, namespace='/'):
    """Return the merged ``{name: value}`` of parameter files, then ``name:=value`` overrides.

    Standard parameters of every node (``is_standard_parameter``) are accepted and dropped.

    :param params_files: paths of parameter files, merged as rcl merges them.
    :param overrides: strings ``name:=value`` (or ``(name, value)`` pairs), applied last.
    :param node_name: the node whose entries apply.
    :param namespace: the node's namespace.
    :raises ValueError: on unreadable files, files without an entry for the node, malformed
        overrides or unknown names.
    """
    if isinstance(params_files, (str, Path)):
        params_files = [params_files]
    params = _entries_for_node(list(params_files or ()),
                               fully_qualified_name(node_name, namespace))
    for item in overrides or ():
        name, value = parse_override(item) if isinstance(item, str) else item
        params[name] = value
    params = {k: v for k, v in params.items() if not is_standard_parameter(k)}
    _check_known(params)
    return params


def load_settings(params_files=(), overrides=(), node_name=DEFAULT_NODE_NAME, namespace='/'):
    """Return validated ``(FilterSettings, NodeSettings)`` from parameter files and overrides.

    :param params_files: a path or paths of ROS 2 parameter files (``--params-file``).
    :param overrides: ``name:=value`` strings (``-p``), applied last.
    :param node_name: whose entries of the files apply.
    :param namespace: the node's namespace.
    :raises ValueError: naming the unknown parameter or the bad value and what is allowed.
    """
    params = merge_parameters(params_files, overrides, node_name, namespace)
    return settings_from_parameters(params)


def _yaml_scalar(value):
    """Return ``value`` written as a YAML scalar that reads back with the same type."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        text = repr(value)
        if 'e' in text and '.' not in text.split('e')[0]:
            mantissa, exp = text.split('e')
            text = f'{mantissa}.0e{exp}'
        return text
    if isinstance(value, int):
        return str(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_yaml_scalar(v) for v in value) + ']'
    return repr(str(value)) if value == '' else str(value)


def render_default_params_yaml():
    """Return the text of ``config/estimator.yaml``: every parameter at its default value."""
    lines = [
        '# Default parameters of the attitude_estimator node and of `estimator replay`.',
        '# Generated from estimator/settings.py by `python -m estimator.params`; do not edit by',
        '# hand (test/test_params.py checks that it matches the settings).',
        '/**:',
        '  ros__parameters:',
    ]
    for f in parameter_fields():
        default = f.default_factory() if f.default is MISSING else f.default
        meta = f.metadata
        comment = meta['description']
        if meta['unit']:
            comment += f' [{meta["unit"]}]'
        if meta['choices']:
            comment += f' ({" | ".join(meta["choices"])})'
        if meta['read_only']:
            comment += ' (read-only)'
        lines.extend(textwrap.wrap(comment, 95, initial_indent='    # ',
                                   subsequent_indent='    #   ', break_on_hyphens=False))
        lines.append(f'    {f.name}: {_yaml_scalar(default)}')
    return '\n'.join(lines) + '\n'


if __name__ == '__main__':
    sys.stdout.write(render_default_params_yaml())
