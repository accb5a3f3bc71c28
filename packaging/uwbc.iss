; Inno Setup script for the Windows installer of uwbc (see packaging/README.md, "Windows").
;
; Build on Windows, from the project root, after the PyInstaller bundle:
;   py -3.11 -m venv .venv && .venv\Scripts\pip install -e .[dist]
;   .venv\Scripts\pyinstaller --noconfirm --distpath dist --workpath build\pyinstaller packaging\uwbc.spec
;   iscc /DAppVersion=0.1.0 packaging\uwbc.iss      (AppVersion: the version in pyproject.toml)
; Output: dist\uwbc-<version>-windows-x64-setup.exe
;
; The program goes to Program Files\uwbc (or the user's programs folder when installed without
; administrator rights). The calibration database is never there: it lives in the user's data
; folder (platformdirs: %LOCALAPPDATA%\uwbc\uwbc\calibration.db), which neither an upgrade nor
; an uninstall touches.

#ifndef AppVersion
  #error Pass the version: iscc /DAppVersion=X.Y.Z packaging\uwbc.iss
#endif

[Setup]
AppId={{6B1E0C53-3C2B-4B8E-9A55-5557424300A1}
AppName=UWB Commissioning
AppVersion={#AppVersion}
AppPublisher=uwbc
DefaultDirName={autopf}\uwbc
DefaultGroupName=UWB Commissioning
PrivilegesRequiredOverridesAllowed=dialog
ArchitecturesAllowed=x64compatible
ArchitecturesInstallIn64BitMode=x64compatible
OutputDir=..\dist
OutputBaseFilename=uwbc-{#AppVersion}-windows-x64-setup
SetupIconFile=..\resources\icons\uwbc.ico
UninstallDisplayIcon={app}\uwbc.exe
Compression=lzma2
SolidCompression=yes
WizardStyle=modern
; An upgrade replaces the program files of the previous version in place.
UsePreviousAppDir=yes
CloseApplications=yes

[Files]
Source: "..\dist\uwbc\*"; DestDir: "{app}"; Flags: ignoreversion recursesubdirs createallsubdirs
Source: "..\resources\sites\*"; DestDir: "{app}\sites"; Flags: ignoreversion

[InstallDelete]
; Files of an older bundle that the new one no longer has.
Type: filesandordirs; Name: "{app}\_internal"

[Icons]
Name: "{group}\UWB Commissioning"; Filename: "{app}\uwbc.exe"; Parameters: "wizard"
Name: "{autodesktop}\UWB Commissioning"; Filename: "{app}\uwbc.exe"; Parameters: "wizard"; Tasks: desktopicon

[Tasks]
Name: "desktopicon"; Description: "Create a desktop shortcut"; Flags: unchecked

[Run]
Filename: "{app}\uwbc.exe"; Parameters: "wizard"; Description: "Start UWB Commissioning"; Flags: nowait postinstall skipifsilent
