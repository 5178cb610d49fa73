"""The page (package data of mpclab: HTML, JavaScript, CSS and vendored libraries)."""
