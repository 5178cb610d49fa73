"""The bench: what every controller step costs (mpclab bench). See README.md beside this file."""
