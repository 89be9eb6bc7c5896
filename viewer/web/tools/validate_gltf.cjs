// The Khronos glTF validator on one .glb: prints its report as JSON, exits 1 when it has errors.
// usage: node validate_gltf.cjs FILE.glb
const fs = require("fs");
const validator = require("gltf-validator");

const file = process.argv[2];
validator.validateBytes(new Uint8Array(fs.readFileSync(file)), { maxIssues: 200 })
  .then((report) => {
    process.stdout.write(JSON.stringify(report, null, 1));
    process.exit(report.issues.numErrors > 0 ? 1 : 0);
  })
  .catch((error) => {
    process.stderr.write(`${file}: the validator failed: ${error}\n`);
    process.exit(2);
  });
