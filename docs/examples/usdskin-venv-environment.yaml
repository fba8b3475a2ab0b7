# An Open Job Description environment that activates a studio's usdskin install (a venv) for
# every session of a usdskin job: a Deadline Cloud queue environment, or for `openjd run`:
#   openjd run JOBDIR/template.yaml --environment usdskin-venv-environment.yaml -p UsdskinVenv=/studio/venvs/usdskin ...
# For rez or conda, replace the activation line (see docs/farm.md, "Submit it to AWS Deadline Cloud").
specificationVersion: environment-2023-09
parameterDefinitions:
- name: UsdskinVenv
  type: PATH
  objectType: DIRECTORY
  dataFlow: IN
  description: The virtual environment usdskin is installed in, as the workers see it.
environment:
  name: StudioUsdskin
  description: Puts the studio's usdskin install first on the PATH of every command of the session.
  script:
    actions:
      onEnter:
        command: bash
        args: ["{{Env.File.Activate}}"]
    embeddedFiles:
    - name: Activate
      type: TEXT
      data: |
        set -eu
        . "{{Param.UsdskinVenv}}/bin/activate"
        command -v usdskin > /dev/null || { echo "no usdskin in {{Param.UsdskinVenv}}" >&2; exit 1; }
        # an Open Job Description action sets the session's variables by printing them
        echo "openjd_env: VIRTUAL_ENV=$VIRTUAL_ENV"
        echo "openjd_env: PATH=$PATH"
