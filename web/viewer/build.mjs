// Builds the /viewer bundle into ../../server/embodiedsplat_server/viewer_static (or the folder given as
// the first argument): viewer.js (esbuild, one ES module, three.js + Spark inside: no CDN), index.html,
// viewer.css, and build-info.json with the hash of the sources (checked by check_bundle.py and the tests).
import { createHash } from "node:crypto";
import { copyFileSync, mkdirSync, readFileSync, readdirSync, writeFileSync } from "node:fs";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import * as esbuild from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const out = resolve(process.argv[2] || join(here, "../../server/embodiedsplat_server/viewer_static"));

// the files whose bytes define the bundle; check_bundle.py hashes the same list the same way
export function sourceFiles() {
  const src = readdirSync(join(here, "src")).sort().map((f) => `src/${f}`);
  return ["build.mjs", "package.json", "package-lock.json", ...src];
}

export function sourcesHash() {
  const h = createHash("sha256");
  for (const f of sourceFiles()) {
    h.update(`${f}\n`);
    h.update(readFileSync(join(here, f)));
    h.update("\n");
  }
  return h.digest("hex");
}

mkdirSync(out, { recursive: true });
await esbuild.build({
  entryPoints: [join(here, "src/viewer.js")],
  bundle: true,
  format: "esm",
  minify: true,
  target: "es2022",
  outfile: join(out, "viewer.js"),
  legalComments: "eof",
  logLevel: "warning",
});
copyFileSync(join(here, "src/index.html"), join(out, "index.html"));
copyFileSync(join(here, "src/viewer.css"), join(out, "viewer.css"));
const lock = JSON.parse(readFileSync(join(here, "package-lock.json"), "utf8"));
const version = (name) => lock.packages[`node_modules/${name}`].version;
const info = {
  sources_sha256: sourcesHash(),
  files: sourceFiles(),
  packages: { "@sparkjsdev/spark": version("@sparkjsdev/spark"), three: version("three"), esbuild: version("esbuild") },
};
writeFileSync(join(out, "build-info.json"), `${JSON.stringify(info, null, 2)}\n`);
console.log(`built ${out}`);
