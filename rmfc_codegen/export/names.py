"""The names an exported package takes, and the rules a prefix must obey so that none of
them collides (issue 18): `package_file_names`, `package_identifiers`, `prefix_problem`.

Owns no equation and no template text; `files.TEMPLATES` and the templates are the truth,
and tests/test_export_hygiene.py checks these lists against the rendered package (every
file it writes, every identifier its header and source declare with the prefix). A prefix
is refused, by one rule each, if it would
- name one of the package's files, build products or build targets twice (also ignoring
  case: a case-insensitive file system or `make` on one folder);
- shadow a C or POSIX standard header (or a glibc / newlib internal one) once the package's
  folder is on the include path: `NAME.h` would be found instead of `<NAME.h>`;
- be a target name that Make or CMake reserve or generate (`all`, `clean`, `install`, ...);
- make two of the package's identifiers equal in their first 31 characters (C99 5.2.4.1
  guarantees only 31 significant initial characters of an external identifier);
- give an external name that C99 7.26 and 7.1.3 reserve for future library directions
  (`isX`, `toX`, `strX`, `memX`, `wcsX` with X a lowercase letter).
"""

from __future__ import annotations

import re

SIGNIFICANT = 31  # C99 5.2.4.1: significant initial characters of an external identifier

# Files and build products besides NAME.h / NAME.c (files.TEMPLATES, Makefile.j2,
# CMakeLists.txt.j2).
FIXED_FILES = ("example_main.c", "Makefile", "CMakeLists.txt", "README.md")
FIXED_PRODUCTS = ("example_main.o", "example")

# Headers of ISO C (C99, C11, C17) and POSIX.1-2017, and internal headers of glibc and newlib
# that standard headers include (features.h: `libc-header-start.h: error` if shadowed).
C_HEADERS = frozenset(
    "assert complex ctype errno fenv float inttypes iso646 limits locale math setjmp signal "
    "stdalign stdarg stdatomic stdbool stddef stdint stdio stdlib stdnoreturn string tgmath "
    "threads time uchar wchar wctype".split()
)
POSIX_HEADERS = frozenset(
    "aio arpa cpio dirent dlfcn fcntl fmtmsg fnmatch ftw glob grp iconv langinfo libgen "
    "monetary mqueue ndbm net netdb netinet nl_types poll pthread pwd regex sched search "
    "semaphore spawn strings stropts sys syslog tar termios trace ulimit unistd utime utmpx "
    "wordexp".split()
)
LIBC_INTERNAL_HEADERS = frozenset(
    "features alloca endian malloc memory values bits gnu linux asm machine newlib reent "
    "ieeefp sched_param stdc_predef libintl error err getopt paths shadow ar elf link "
    "sgtty syscall sysexits ttyent".split()
)
# Targets Make conventions or CMake reserve or generate (CMake policy CMP0037 and its
# generators: Makefile, Ninja, Visual Studio, Xcode), compared ignoring case.
BUILD_TARGETS = frozenset(
    "all clean install uninstall test check help depend dist distclean preinstall package "
    "package_source edit_cache rebuild_cache list_install_components all_build zero_check "
    "run_tests install_local install_strip experimental nightly continuous "
    "nightlymemorycheck".split()
)

# Identifiers of the package (templates/header.h.j2, source.c.j2): NAME_ + these, and
# NAME_UPPER_ + the macros. The header's names and the external ones must be distinct in 31
# characters; the source's static names (internal identifiers) in C99's 63.
EXTERNAL_SUFFIXES = ("init", "step", "default_params", "set_limits", "export_limits")
HEADER_SUFFIXES = (*EXTERNAL_SUFFIXES, "params", "state", "real", "limits")
STATIC_SUFFIXES = ("theta0_data", "theta0_box", "all_finite", "theta0_in_box", "bits_are_float",
                   "bits_are_double", "phase_step", "period", "plausible", "refuse")
INTERNAL_SIGNIFICANT = 63
MACRO_SUFFIXES = (
    "H", "RMFC_CODEGEN_VERSION", "CASADI_VERSION", "CONFIG_SHA256", "N", "RULES", "N_THETA",
    "N_Z", "SAMPLE_TIME", "MU_FLOOR", "SZ_ARG", "SZ_RES", "SZ_IW", "SZ_W", "STACK_BYTES",
    "STATE_BYTES", "OK", "ERR_INPUT", "ERR_NONFINITE", "ERR_ARGUMENT", "ERR_GATE",
    "DISCRETISATION", "COUPLING", "DISTURBANCE_GAIN", "EFFORT_CLAMP", "SATURATED",
)
# Names the kernel and the example use without the prefix (ctext keeps CasADi's own).
OTHER_IDENTIFIERS = ("casadi_real", "casadi_int", "controller", "main")

# C99 7.26.2, .10, .11, .12 with 7.1.3: reserved as external names whatever is included.
# (7.26's macro prefixes E[0-9A-Z], LC_, SIG are reserved only where <errno.h>, <locale.h>
# or <signal.h> is included; the package includes none of them with its names.)
RESERVED_FUNCTIONS = re.compile(r"(is|to|str|mem|wcs)[a-z]")


def package_file_names(prefix: str) -> tuple[str, ...]:
    """Every file the package writes or its Makefile / CMake build makes in its folder."""
    return (
        f"{prefix}.h", f"{prefix}.c", *FIXED_FILES, f"{prefix}.o", f"lib{prefix}.a",
        *FIXED_PRODUCTS,
    )


def build_targets(prefix: str) -> tuple[str, ...]:
    """The package's own targets: CMake's library and example, Make's library and example."""
    return (prefix, f"{prefix}_example", f"lib{prefix}.a", "example")


def header_identifiers(prefix: str) -> tuple[str, ...]:
    """Every identifier the package's header declares (its functions, types, macros)."""
    up = prefix.upper()
    return (*(f"{prefix}_{s}" for s in HEADER_SUFFIXES), *(f"{up}_{s}" for s in MACRO_SUFFIXES))


def package_identifiers(prefix: str) -> tuple[str, ...]:
    """Every identifier the package's header and source declare with the prefix."""
    return (*header_identifiers(prefix), *(f"{prefix}_{s}" for s in STATIC_SUFFIXES))


def _identifier_clash(prefix: str) -> tuple[str, str] | None:
    clash = _first_clash(header_identifiers(prefix) + OTHER_IDENTIFIERS, lambda s: s[:SIGNIFICANT])
    if clash:
        return clash
    return _first_clash(package_identifiers(prefix), lambda s: s[:INTERNAL_SIGNIFICANT])


def longest_prefix() -> int:
    """The most characters a prefix may have before two of its identifiers are alike."""
    return max(k for k in range(1, SIGNIFICANT + 1) if _identifier_clash("p" * k) is None)


def _first_clash(names: tuple[str, ...], key) -> tuple[str, str] | None:
    """The first two names (by position, so also two equal ones) with the same key."""
    seen: dict[str, str] = {}
    for name in names:
        k = key(name)
        if k in seen:
            return seen[k], name
        seen[k] = name
    return None


def prefix_problem(prefix: str) -> str | None:
    """None if `prefix` (already a C identifier) obeys every rule of the module docstring,
    else the message of the first rule it breaks."""
    low = prefix.lower()
    clash = _first_clash(package_file_names(prefix) + build_targets(prefix)[:2], str.lower)
    if clash:
        return f"{prefix!r} names two files or targets of the package alike: {clash[0]}, {clash[1]}"
    if low in C_HEADERS | POSIX_HEADERS | LIBC_INTERNAL_HEADERS:
        return f"{prefix!r}.h would shadow the standard or system header <{low}.h>"
    for target in build_targets(prefix)[:2]:
        if target.lower() in BUILD_TARGETS:
            return f"{prefix!r} gives the build target {target!r}, which Make or CMake reserve"
    clash = _identifier_clash(prefix)
    if clash:
        return (
            f"{prefix!r} ({len(prefix)} characters) makes {clash[0]} and {clash[1]} the same "
            f"in C99's {SIGNIFICANT} significant characters (at most {longest_prefix()})"
        )
    for name in (f"{prefix}_{s}" for s in EXTERNAL_SUFFIXES):
        if RESERVED_FUNCTIONS.match(name):
            return f"{prefix!r} gives {name}, a name C99 7.26 reserves for the library"
    return None
