name: funnel-certify
description: >-
  Certify a spec with funnel-certify (certify run), gate the job on the certified probability
  and upload the certificate, the statement, the HTML report and the JUnit file as an artifact.
author: funnel-certify
branding:
  icon: check-circle
  color: green

inputs:
  spec:
    description: The spec file (JSON or YAML), relative to the workspace.
    required: true
  min-probability:
    description: >-
      Sequential gate (certify run --min-probability): the step fails unless the certified
      lower bound reaches this probability. Empty: no gate.
    required: false
    default: ""
  key:
    description: >-
      Path of the ECDSA P-256 signing key PEM (write a secret to a file in an earlier step).
      Empty: CERTIFY_SIGNING_KEY if set, else a development key made for this run.
    required: false
    default: ""
  out-dir:
    description: Folder for certificate.dsse.json, statement.json, report.html and junit.xml.
    required: false
    default: certify-out
  artifact-name:
    description: Name of the uploaded artifact.
    required: false
    default: certificate
  python-version:
    description: Python used to install and run the tool (the lock is for 3.11).
    required: false
    default: "3.11"

outputs:
  certificate:
    description: Path of the signed certificate (DSSE envelope).
    value: ${{ steps.run.outputs.certificate }}
  junit:
    description: Path of the JUnit XML file of the checks.
    value: ${{ steps.run.outputs.junit }}

runs:
  using: composite
  steps:
    - name: Set up Python
      uses: actions/setup-python@v5
      with:
        python-version: ${{ inputs.python-version }}

    - name: Install funnel-certify from the lock
      shell: bash
      run: |
        python -m venv "$RUNNER_TEMP/funnel-certify"
        "$RUNNER_TEMP/funnel-certify/bin/python" -m pip install -q --require-hashes \
          -r "$GITHUB_ACTION_PATH/requirements.lock"
        "$RUNNER_TEMP/funnel-certify/bin/python" -m pip install -q --no-deps --no-build-isolation \
          "$GITHUB_ACTION_PATH"
        echo "$RUNNER_TEMP/funnel-certify/bin" >> "$GITHUB_PATH"

    - name: certify run
      id: run
      shell: bash
      env:
        SPEC: ${{ inputs.spec }}
        MIN_PROBABILITY: ${{ inputs.min-probability }}
        KEY: ${{ inputs.key }}
        OUT: ${{ inputs.out-dir }}
      run: |
        args=(run "$SPEC" --out "$OUT" --report --junit "$OUT/junit.xml")
        if [ -n "$MIN_PROBABILITY" ]; then args+=(--min-probability "$MIN_PROBABILITY"); fi
        if [ -n "$KEY" ]; then args+=(--key "$KEY"); fi
        echo "certificate=$OUT/certificate.dsse.json" >> "$GITHUB_OUTPUT"
        echo "junit=$OUT/junit.xml" >> "$GITHUB_OUTPUT"
        certify "${args[@]}"

    - name: Upload the certificate and report
      if: ${{ always() }}
      uses: actions/upload-artifact@v4
      with:
        name: ${{ inputs.artifact-name }}
        path: |
          ${{ inputs.out-dir }}/certificate.dsse.json
          ${{ inputs.out-dir }}/statement.json
          ${{ inputs.out-dir }}/report.html
          ${{ inputs.out-dir }}/junit.xml
        if-no-files-found: warn
