"""The spine of magrehab: contracts every node uses (config, messages, bus) and the CLI that composes them."""
