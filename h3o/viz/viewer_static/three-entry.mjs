// The parts of three.js the occupancy viewer (viewer.js) uses, bundled by build-three.sh into one script
// that defines the global THREE.
export {
  BoxGeometry, BufferAttribute, BufferGeometry, Color, DataTexture, DoubleSide, EdgesGeometry, Float32BufferAttribute,
  Group, LinearMipmapLinearFilter, LineBasicMaterial, LineSegments, Mesh, MeshBasicMaterial, NearestFilter,
  PerspectiveCamera, Scene, SRGBColorSpace, TextureLoader, WebGLRenderer,
} from 'three';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
