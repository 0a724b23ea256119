// The Khronos glTF validator (npm `gltf-validator`) on one .glb/.gltf file: prints the report's issue
// counts and messages as JSON and exits 1 when it has errors or warnings.
//   npm install -g gltf-validator@2.0.0-dev.3.10
//   NODE_PATH="$(npm root -g)" node bench/gltf_validate.js runs/walk10/sequence.glb
const fs = require("fs");
const validator = require("gltf-validator");

const path = process.argv[2];
if (!path) {
  console.error("usage: node bench/gltf_validate.js FILE.glb");
  process.exit(2);
}
validator
  .validateBytes(new Uint8Array(fs.readFileSync(path)), { maxIssues: 100 })
  .then((report) => {
    const i = report.issues;
    const out = {
      file: path,
      validator: report.validatorVersion,
      errors: i.numErrors,
      warnings: i.numWarnings,
      infos: i.numInfos,
      hints: i.numHints,
      messages: i.messages.map((m) => `${m.code} ${m.pointer || ""}: ${m.message}`),
    };
    console.log(JSON.stringify(out, null, 1));
    process.exit(i.numErrors || i.numWarnings ? 1 : 0);
  })
  .catch((err) => {
    console.error(String(err));
    process.exit(2);
  });
