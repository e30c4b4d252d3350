"""
Write the README's tables of node parameters from the nodes' own declarations.

Usage (after `source src/bootstrap.sh`)::

    python -m trunk_system.param_docs            # print the tables
    python -m trunk_system.param_docs --readme   # replace the README's block

Each node is constructed in-process (private context, default parameters file) and
its declared parameters are listed with their descriptor: type, default, read-only,
range and description. So the README cannot drift from the code.
"""

import argparse
import importlib
import sys

NODES = [
    ('trunk_sim', 'simulator', 'trunk_sim.simulator_node', 'SimulatorNode'),
    ('trunk_vision', 'shape_estimator', 'trunk_vision.shape_estimator_node',
     'ShapeEstimatorNode'),
    ('trunk_controller', 'controller', 'trunk_controller.controller_node', 'ControllerNode'),
    ('trunk_kinematics', 'shape_publisher', 'trunk_kinematics.shape_publisher_node',
     'ShapePublisher'),
]


def _node_class(module: str, name: str):
    mod = importlib.import_module(module)
    if hasattr(mod, name):
        return getattr(mod, name)
    from rclpy.node import Node
    classes = [v for v in vars(mod).values()
               if isinstance(v, type) and issubclass(v, Node) and v is not Node
               and v.__module__ == mod.__name__]
    if len(classes) != 1:
        raise RuntimeError(f'cannot tell the node class of {module}')
    return classes[0]


def _fmt(value) -> str:
    if isinstance(value, float):
        return f'{value:g}'
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_fmt(v) for v in value) + ']'
    if isinstance(value, str):
        return repr(value)
    return str(value)


def tables() -> str:
    """Return markdown: one table per node, then the shared description."""
    import rclpy
    from rclpy.parameter import Parameter
    from trunk_kinematics import load_parameters
    from trunk_kinematics.testing import RosHarness

    from trunk_kinematics.config import robot_values, shared_parameter_names

    values = load_parameters()
    overrides = [Parameter(k, value=v) for k, v in values.items()]
    # the robot description's names (declare_robot_parameters declares them in every
    # node) go to the shared table, once
    shared = set(shared_parameter_names(robot_values(values)))
    out = []
    shared_rows = {}
    with RosHarness() as ros:
        for package, executable, module, cls_name in NODES:
            cls = _node_class(module, cls_name)
            node = cls(context=ros.context, parameter_overrides=overrides)
            rows = []
            # a node on a parameter table (trunk_kinematics.params) gives its own rows,
            # in the table's order; the others are read from their declarations
            table = getattr(node, 'parameter_table', None)
            if table is not None:
                # a spec without a default in the table shows the node's value
                rows = [row.replace('| (node) |',
                                    f'| {_fmt(node.get_parameter(spec.name).value)} |')
                        for spec, row in zip(table, table.readme_rows())]
            for name in sorted(node._parameters):
                if name in ('use_sim_time', 'start_type_description_service') or \
                        (table is not None and name in table):
                    continue
                desc = node.describe_parameters([name])[0]
                value = node.get_parameter(name).value
                extra = []
                if desc.read_only:
                    extra.append('read-only')
                for r in desc.floating_point_range:
                    extra.append(f'range [{r.from_value:g}, {r.to_value:g}]')
                for r in desc.integer_range:
                    extra.append(f'range [{r.from_value}, {r.to_value}]')
                text = desc.description.replace('|', '\\|')
                row = (f'| `{name}` | {_fmt(value)} | {text}'
                       f'{" (" + "; ".join(extra) + ")" if extra else ""} |')
                if name in shared:
                    shared_rows[name] = row
                else:
                    rows.append(row)
            node_name = node.get_name()
            node.destroy_node()
            out.append(f'**{package}/{executable}** (node `{node_name}`)\n')
            out.append('| parameter | default | description |')
            out.append('| --- | --- | --- |')
            out += rows or ['| (none beyond the shared ones) | | |']
            out.append('')
    out.append('**Shared by every node** (the `/**` section of the parameters file; '
               'read-only)\n')
    out.append('| parameter | default | description |')
    out.append('| --- | --- | --- |')
    out += [shared_rows[k] for k in sorted(shared_rows)]
    del rclpy
    return '\n'.join(out) + '\n'


def readme_block(text: str) -> str:
    """Return the README's parameters block (its body) for the tables ``text``."""
    return ('(written by `python -m trunk_system.param_docs --readme` from '
            "the nodes' declarations)\n\n" + text)


def main(argv=None) -> int:
    """Print the tables or write them into the README."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    p.add_argument('--readme', action='store_true', help='replace the README block')
    args = p.parse_args(argv)
    text = tables()
    if not args.readme:
        print(text)
        return 0
    from trunk_system.figures import readme_path, replace_block
    readme = readme_path()
    with open(readme, 'r', encoding='utf-8') as f:
        content = f.read()
    content = replace_block(content, 'parameters', readme_block(text))
    with open(readme, 'w', encoding='utf-8') as f:
        f.write(content)
    return 0


if __name__ == '__main__':
    sys.exit(main())
