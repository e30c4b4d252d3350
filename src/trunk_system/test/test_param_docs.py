"""The README's parameter tables are the nodes' own declarations, as param_docs writes them."""
from trunk_system.figures import readme_path, replace_block
from trunk_system.param_docs import readme_block, tables


def test_the_readme_s_parameter_tables_are_the_nodes_declarations():
    with open(readme_path(), 'r', encoding='utf-8') as f:
        readme = f.read()
    written = replace_block(readme, 'parameters', readme_block(tables()))
    # a default or a description changed in a node without the README: refresh it with
    # `python -m trunk_system.param_docs --readme`
    assert readme == written
