# PyInstaller spec: one-folder bundle of the uwbc command and wizard (Linux and Windows).
#
#   make dist            (Linux: installs the pinned `dist` extra, builds, makes the archive)
#   pyinstaller --noconfirm --distpath dist --workpath build/pyinstaller packaging/uwbc.spec
#
# The bundle is dist/uwbc/ with the executable dist/uwbc/uwbc (uwbc.exe on Windows). The shipped
# data (resources/, calibration_db/) sit beside the `app` package inside the bundle, where
# app/resources.py looks for them. The version comes from pyproject.toml (copied into the
# bundle as app/_version.txt). See packaging/README.md for what is left out and why.
import sys
import tomllib
from pathlib import Path

root = Path(SPECPATH).parent
version = tomllib.loads((root / "pyproject.toml").read_text())["project"]["version"]
version_file = Path(workpath) / "_version.txt"
version_file.parent.mkdir(parents=True, exist_ok=True)
version_file.write_text(version + "\n")

WINDOWS = sys.platform == "win32"

# Qt modules the application never imports (PySide6-Essentials ships them all).
QT_UNUSED = [
    "Qt3DAnimation", "Qt3DCore", "Qt3DExtras", "Qt3DInput", "Qt3DLogic", "Qt3DRender",
    "QtBluetooth", "QtCharts", "QtConcurrent", "QtDataVisualization", "QtDBus", "QtDesigner",
    "QtHelp", "QtLabsStyleKit", "QtMultimedia", "QtMultimediaWidgets", "QtNetwork", "QtNfc",
    "QtPdf", "QtPdfWidgets", "QtPositioning", "QtQml",
    "QtQmlFeatures", "QtQuick", "QtQuick3D", "QtQuickControls2", "QtQuickTest",
    "QtQuickWidgets", "QtRemoteObjects", "QtScxml", "QtSensors", "QtSerialPort", "QtSpatialAudio",
    "QtSql", "QtStateMachine", "QtTest", "QtTextToSpeech", "QtUiTools", "QtWebChannel",
    "QtWebEngineCore", "QtWebEngineWidgets", "QtWebSockets", "QtXml",
]

excludes = [
    "tkinter", "_tkinter", "matplotlib", "IPython", "pytest", "_pytest", "hypothesis",
    "importlinter", "grimp", "pyinstaller", "PyInstaller", "setuptools", "pip", "wheel",
    "lib2to3", "pyqtgraph.opengl", "pyqtgraph.examples",
    "pyqtgraph.jupyter", "OpenGL", "cupy", "numba", "h5py", "pandas", "PyQt5", "PyQt6",
    "PySide2", "tests", "ssl", "_ssl", "_hashlib",
] + [f"PySide6.{m}" for m in QT_UNUSED]

a = Analysis(
    [str(root / "app" / "__main__.py")],
    pathex=[str(root)],
    datas=[
        (str(root / "resources"), "resources"),
        (str(root / "calibration_db"), "calibration_db"),
        (str(version_file), "app"),
    ],
    # The sub-commands are imported by name (app/commands/__init__.py lists them).
    hiddenimports=[f"app.commands.{p.stem}" for p in sorted((root / "app" / "commands").glob("*.py"))
                   if p.stem != "__init__"],
    excludes=excludes,
    noarchive=False,
)

# Qt plugins: the platforms the tool runs on (xcb and wayland on a Linux desktop, offscreen for
# headless runs and tests, windows on Windows), the image formats the floor plan and report need,
# nothing else. Translations are dropped: the interface is English only.
KEEP_PLATFORMS = {"libqxcb.so", "libqoffscreen.so", "libqminimal.so", "libqwayland.so",
                  "qwindows.dll", "qoffscreen.dll", "qminimal.dll"}
DROP_PLUGINS = {"libqgtk3.so"}  # the GTK theme alone pulls in GTK, GDK, cairo and pango
# Libraries only the dropped plugins need.
DROP_LIBS = ("libgtk-3", "libgdk-3", "libgdk_pixbuf", "libcairo", "libpango", "libatk",
             "libepoxy", "libQt6EglFS", "libQt6EglFs", "libthai", "libdatrie", "libfribidi")
DROP_PLUGIN_DIRS = {"qmltooling", "sqldrivers", "designer", "networkinformation", "tls",
                    "egldeviceintegrations", "wayland-graphics-integration-server",
                    "printsupport", "multimedia", "position", "sensors", "texttospeech",
                    "webview", "canbus", "geoservices", "scxmldatamodel", "renderers",
                    "sceneparsers", "assetimporters", "qmllint", "generic", "vectorimageformats"}

QT_LIB_DROP = ["Qml", "QmlMeta", "QmlModels", "QmlWorkerScript", "QmlCore", "Quick", "QuickControls2",
               "QuickTemplates2", "QuickWidgets", "QuickTest", "QuickShapes", "QuickLayouts",
               "QuickDialogs2", "QuickEffects", "Designer", "DesignerComponents", "Help", "Sql",
               "Test", "UiTools", "Pdf", "VirtualKeyboard", "LabsStyleKit", "ShaderTools",
               "WaylandCompositor", "WebSockets", "Multimedia", "3D"]


def _keep(dest: str) -> bool:
    d = dest.replace("\\", "/")
    if "/translations/" in d or d.endswith(".qm"):
        return False
    if "/plugins/" in d:
        sub = d.split("/plugins/", 1)[1].split("/")
        if sub[0] in DROP_PLUGIN_DIRS:
            return False
        if sub[0] == "platforms" and sub[-1] not in KEEP_PLATFORMS:
            return False
        if sub[-1] in DROP_PLUGINS:
            return False
    name = d.rsplit("/", 1)[-1]
    if name.startswith(DROP_LIBS) or ".egg-info" in d:  # the egg-info is the source tree's
        return False
    if name.startswith(tuple(f"{m}." for m in QT_UNUSED)):  # bindings a hook still pulled in
        return False
    # Qt libraries only unused modules and dropped plugins need (Gui itself needs DBus).
    return not name.startswith(tuple(f"{p}Qt6{m}" for p in ("lib", "") for m in QT_LIB_DROP))


a.binaries = [b for b in a.binaries if _keep(b[0])]
a.datas = [d for d in a.datas if _keep(d[0])]

pyz = PYZ(a.pure)
exe = EXE(
    pyz, a.scripts, [],
    exclude_binaries=True,
    name="uwbc",
    console=True,  # the same executable is the CLI; the wizard opens its own window
    icon=str(root / "resources" / "icons" / ("uwbc.ico" if WINDOWS else "uwbc.png")),
    upx=False,
)
# No strip here: it breaks the wheels' relocated OpenBLAS libraries ("not page-aligned");
# build-dist.sh strips the debug symbols of the interpreter library alone.
coll = COLLECT(exe, a.binaries, a.datas, name="uwbc", upx=False)
