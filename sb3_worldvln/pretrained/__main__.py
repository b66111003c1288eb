"""``python -m sb3_worldvln.pretrained``: the registered models and their recorded SR per instruction style."""

from sb3_worldvln.pretrained import format_table, names

print(format_table() if names() else "no pretrained models are registered in this version")
